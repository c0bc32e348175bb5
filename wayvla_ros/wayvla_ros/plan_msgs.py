"""Plan <-> WaypointPlan conversion (planner publishes, executor and telemetry read)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from wayvla_core.types import Plan, Waypoint
from wayvla_msgs.msg import Waypoint as WaypointMsg
from wayvla_msgs.msg import WaypointPlan
from wayvla_ros.convert import seconds_from_stamp, stamp_from_seconds


def plan_to_msg(plan: Plan, request_id: int, joint_names: Sequence[str], gripper_names: Sequence[str],
                stamp_s: float, request_received_s: float = 0.0, decode_start_s: float = 0.0,
                decode_end_s: float = 0.0, injected_delay_ms: float = 0.0) -> WaypointPlan:
    """A WaypointPlan; header.stamp = the observation time the plan was decoded from."""
    msg = WaypointPlan(request_id=int(request_id), joint_names=list(joint_names), gripper_names=list(gripper_names),
                       ends_plan=bool(plan.ends), decoder=plan.decoder, backbone_passes=int(plan.backbone_passes),
                       injected_delay_ms=float(injected_delay_ms))
    msg.header.stamp = stamp_from_seconds(stamp_s)
    msg.request_received = stamp_from_seconds(request_received_s)
    msg.decode_start = stamp_from_seconds(decode_start_s)
    msg.decode_end = stamp_from_seconds(decode_end_s)
    for w in plan.waypoints:
        wm = WaypointMsg(duration=int(w.duration))
        wm.q = np.asarray(w.q, dtype=np.float64).tolist()
        wm.gripper_closed = [bool(g) for g in np.asarray(w.gripper_closed).ravel()]
        msg.waypoints.append(wm)
    return msg


def msg_to_plan(msg: WaypointPlan) -> Plan:
    """The plain Plan a message carries, in the message's own joint order (no validation: see the executor)."""
    wps = [Waypoint(q=np.asarray(w.q, dtype=np.float64), gripper_closed=np.asarray(w.gripper_closed, dtype=bool),
                    duration=int(w.duration)) for w in msg.waypoints]
    return Plan(waypoints=wps, ends=bool(msg.ends_plan), decoder=msg.decoder, backbone_passes=int(msg.backbone_passes))


def plan_timing(msg: WaypointPlan) -> dict[str, float]:
    """Timing fields of a plan, s (stamp = observation time)."""
    return {"stamp": seconds_from_stamp(msg.header.stamp), "request_received": seconds_from_stamp(msg.request_received),
            "decode_start": seconds_from_stamp(msg.decode_start), "decode_end": seconds_from_stamp(msg.decode_end),
            "injected_delay_ms": float(msg.injected_delay_ms)}
