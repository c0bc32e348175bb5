"""Plan validation before execution (no ROS): a bad plan is rejected with a reason, never executed.

Checks (docs/architecture.md, safety): joint names and count, gripper names and count, finite values, joint
position limits, 1 <= d <= D (32), K <= M (7). The plan may list its joints in any order; the
accepted plan comes back in the profile's order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from wayvla_core.types import Plan, Waypoint


class PlanRejected(ValueError):
    """A plan failed validation; the message says which check and where."""


@dataclass(frozen=True)
class PlanLimits:
    config_names: tuple[str, ...]
    gripper_names: tuple[str, ...]
    position_lo: np.ndarray  # (n_config,) rad
    position_hi: np.ndarray  # (n_config,) rad
    max_duration: int = 32  # D
    max_blocks: int = 7  # M
    tolerance: float = 1e-6  # rad: a waypoint on the limit (rounding) is not a violation


def validate_plan(msg: Any, limits: PlanLimits) -> Plan:
    """A `Plan` from a WaypointPlan-like object (joint_names, gripper_names, waypoints, ends_plan, ...).

    Raises PlanRejected with the reason. Works on the ROS message itself or any object with the same
    attributes (so it is tested without ROS).
    """
    names = [str(n) for n in getattr(msg, "joint_names", [])]
    grippers = [str(n) for n in getattr(msg, "gripper_names", [])]
    wps: Sequence[Any] = list(getattr(msg, "waypoints", []))
    n, k = len(limits.config_names), len(limits.gripper_names)
    if len(names) != n or set(names) != set(limits.config_names):
        raise PlanRejected(f"joint_names must be the {n} joints {list(limits.config_names)} (any order); "
                           f"got {len(names)}: {names}")
    if len(grippers) != k or set(grippers) != set(limits.gripper_names):
        raise PlanRejected(f"gripper_names must be {list(limits.gripper_names)}; got {grippers}")
    if len(wps) > limits.max_blocks:
        raise PlanRejected(f"plan has {len(wps)} waypoints; at most K = {limits.max_blocks} are allowed")
    order = [names.index(j) for j in limits.config_names]
    gorder = [grippers.index(g) for g in limits.gripper_names]
    out: list[Waypoint] = []
    for i, w in enumerate(wps):
        q = list(getattr(w, "q", []))
        g = list(getattr(w, "gripper_closed", []))
        d = getattr(w, "duration", None)
        if len(q) != n:
            raise PlanRejected(f"waypoint {i} has {len(q)} joint values; {n} are required")
        if len(g) != k:
            raise PlanRejected(f"waypoint {i} has {len(g)} gripper flags; {k} are required")
        try:
            qa = np.asarray([float(v) for v in q], dtype=np.float64)[order]
        except (TypeError, ValueError) as e:
            raise PlanRejected(f"waypoint {i} has a non-numeric joint value ({e})") from None
        bad = [limits.config_names[j] for j in range(n) if not math.isfinite(qa[j])]
        if bad:
            raise PlanRejected(f"waypoint {i} has non-finite values for {bad}")
        tol = limits.tolerance
        over = np.flatnonzero((qa < limits.position_lo - tol) | (qa > limits.position_hi + tol))
        if over.size:
            j = int(over[0])
            raise PlanRejected(f"waypoint {i}: {limits.config_names[j]} = {qa[j]:.4f} rad is outside its limits "
                               f"[{limits.position_lo[j]:.4f}, {limits.position_hi[j]:.4f}]"
                               + (f" (and {over.size - 1} more)" if over.size > 1 else ""))
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not 1 <= int(d) <= limits.max_duration:
            raise PlanRejected(f"waypoint {i} has duration {d!r}; it must be an integer in [1, {limits.max_duration}] "
                               "(d = 0 ends a plan and is carried by ends_plan, not as a waypoint)")
        out.append(Waypoint(q=qa, gripper_closed=np.asarray(g, dtype=bool)[gorder], duration=int(d)))
    return Plan(waypoints=out, ends=bool(getattr(msg, "ends_plan", False)),
                decoder=str(getattr(msg, "decoder", "block_ar")),
                backbone_passes=int(getattr(msg, "backbone_passes", 0)))
