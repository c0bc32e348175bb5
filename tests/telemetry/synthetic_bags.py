"""Synthetic telemetry bags with known timings, written with rosbags as the recorder would.

An episode is a list of `Req`s executed in `wait` mode: request sent, planner decodes, plan arrives,
expert runs, then `motion_ticks` moving states at 30 Hz, after which the next request is sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer

from wayvla_telemetry.typestore import Types

T = 33_333_333  # control tick, ns
MS = 1_000_000
T0 = 1_800_000_000 * 1_000_000_000  # episode start, ns since epoch


@dataclass
class Req:
    request_leg_ms: float = 3.0  # request sent -> planner received
    queue_ms: float = 2.0  # planner received -> decode start
    plan_ms: float = 125.0  # decode start -> decode end
    injected_ms: float = 0.0
    plan_leg_ms: float = 4.0  # decode end + injected -> plan received (bag time)
    expert_ms: float = 160.0  # plan received -> first moving state
    segment_expert_ms: tuple[float, float] = (160.0, 150.0)  # expert latency of waypoint 0 and 1
    motion_ticks: int = 16  # half in waypoint 0, half in waypoint 1
    passes: int = 8
    ends_plan: bool = False
    rejected: bool = False  # the plan is rejected: no motion, the next request follows after 1 tick
    hold_ticks: int = 0  # holding states after the motion


def write_episode(path: Path, reqs: list[Req], decoder: str = "block_ar", storage: str = "mcap",
                  extra_topics: bool = False) -> dict:
    """Write the bag; returns the expected figures computed from the spec (not from the report)."""
    types = Types()
    st = types.store
    Time, Header = st.types["builtin_interfaces/msg/Time"], st.types["std_msgs/msg/Header"]
    PlanRequest, WaypointPlan = st.types["wayvla_msgs/msg/PlanRequest"], st.types["wayvla_msgs/msg/WaypointPlan"]
    ExecutorState, PlanRejection = st.types["wayvla_msgs/msg/ExecutorState"], st.types["wayvla_msgs/msg/PlanRejection"]

    def tm(ns: int):
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def hdr(ns: int):
        return Header(stamp=tm(ns), frame_id="")

    msgs: list[tuple[str, int, object]] = []
    rejected_count = holds = 0

    def state(ns: int, phase: str, rid: int, wp: int = 0, lat: float = 0.0) -> None:
        msgs.append(("/wayvla/executor_state", ns + 500_000, ExecutorState(
            header=hdr(ns), phase=phase, hold_reason="", request_id=rid, waypoint_index=wp, segment_tick=0,
            expert_latency_ms=lat, lookahead=False, plans_rejected=rejected_count, holds=holds, commands_sent=0)))

    t = T0
    expected = {"plan_ms": [], "planner_ms": [], "transport_ms": [], "round_trip_ms": [], "segment_expert_ms": [],
                "motion_ms": [], "moving_ns": 0}
    for i, r in enumerate(reqs):
        rid = i + 1
        sent = t
        recv = sent + round(r.request_leg_ms * MS)
        d0 = recv + round(r.queue_ms * MS)
        d1 = d0 + round(r.plan_ms * MS)
        plan_rx = d1 + round(r.injected_ms * MS) + round(r.plan_leg_ms * MS)
        msgs.append(("/wayvla/plan_request", sent + 300_000, PlanRequest(header=hdr(sent), request_id=rid,
                                                                         instruction="")))
        msgs.append(("/wayvla/plan", plan_rx, WaypointPlan(
            header=hdr(sent), request_id=rid, joint_names=[], gripper_names=[], waypoints=[], ends_plan=r.ends_plan,
            decoder=decoder, backbone_passes=r.passes, request_received=tm(recv), decode_start=tm(d0),
            decode_end=tm(d1), injected_delay_ms=r.injected_ms)))
        expected["plan_ms"].append(r.plan_ms)
        expected["transport_ms"].append(r.plan_leg_ms)
        expected["planner_ms"].append(r.request_leg_ms + r.queue_ms + r.plan_ms + r.injected_ms)
        waiting_until = plan_rx + (T if r.rejected else round(r.expert_ms * MS))
        k = sent
        while k < waiting_until:
            state(k, "waiting_plan", rid - 1)
            k += T
        if r.rejected:
            msgs.append(("/wayvla/plan_rejected", plan_rx + MS, PlanRejection(header=hdr(plan_rx), request_id=rid,
                                                                              reason="joint limits")))
            rejected_count += 1
            t = waiting_until
            continue
        done = waiting_until
        expected["round_trip_ms"].append((done - sent) / MS)
        half = r.motion_ticks // 2
        for j in range(r.motion_ticks):
            wp = 0 if j < half else 1
            state(done + j * T, "moving", rid, wp, r.segment_expert_ms[wp])
        expected["segment_expert_ms"] += list(r.segment_expert_ms)
        expected["motion_ms"].append(r.motion_ticks * T / MS)
        expected["moving_ns"] += r.motion_ticks * T
        t = done + r.motion_ticks * T
        if r.hold_ticks:
            holds += 1
            for j in range(r.hold_ticks):
                state(t + j * T, "holding", rid)
            t += r.hold_ticks * T
    state(t, "idle", 0)
    expected["duty"] = expected["moving_ns"] / (t - T0) if t > T0 else None
    expected["end_markers"] = sum(r.ends_plan for r in reqs)
    expected["rejected"] = rejected_count
    expected["holds"] = holds

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, msgtype in (("/wayvla/plan_request", "wayvla_msgs/msg/PlanRequest"),
                               ("/wayvla/plan", "wayvla_msgs/msg/WaypointPlan"),
                               ("/wayvla/executor_state", "wayvla_msgs/msg/ExecutorState"),
                               ("/wayvla/plan_rejected", "wayvla_msgs/msg/PlanRejection")):
            conns[topic] = w.add_connection(topic, msgtype, typestore=st)
        for topic, ns, m in sorted(msgs, key=lambda x: x[1]):
            w.write(conns[topic], ns, st.serialize_cdr(m, type(m).__msgtype__))
        if extra_topics:  # a topic recorded without a definition, as the recorder stores an unknown type
            c = w.add_connection("/mystery", "mystery_msgs/msg/Blob", msgdef="", rihs01="RIHS01_" + "0" * 64)
            w.write(c, T0, b"\x00\x01\x00\x00abcd")
            w.set_custom_data("wayvla.raw_topics", '[{"topic": "/mystery", "type": "mystery_msgs/msg/Blob", '
                                                   '"reason": "no definition"}]')
    return expected
