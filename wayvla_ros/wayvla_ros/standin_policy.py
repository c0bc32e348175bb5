"""A deterministic scripted policy with the wayvla_core.policy interface and a controlled latency (it answers at
once; the nodes' injected_delay_ms / expert_delay_ms pad it to any latency), plugged in through
`checkpoint:=python:wayvla_ros.standin_policy:make`: for latency and duty-cycle studies (bench/duty_cycle.py),
where only the timing and the segment lengths matter, and for node tests that must not depend on a model.
`WAYVLA_SCRIPTED_DURATION` sets the segment length d (default 8 ticks).

Fault injection (tests/bringup/test_faults.py): with `WAYVLA_STANDIN_FAULTS=DIR`, the expert's next call after a
file `DIR/nan` appears returns non-finite actions, after `DIR/error` raises; each file is removed when used
(one fault per file)."""

from __future__ import annotations

import os
import time
import zlib
from pathlib import Path

import numpy as np

from wayvla_core.profiles import get_profile
from wayvla_core.types import Observation, Plan, Waypoint

# The cameras the nodes feed it (it reads none): those of a real model, so that they wait for the same sensors.
CAMERAS = ("external", "left_wrist")


class ScriptedPlanner:
    """K = 3 waypoints sweeping the joints back and forth around zero, d ticks each; deterministic in the state."""

    cameras = CAMERAS

    def __init__(self, profile: str) -> None:
        self.profile = get_profile(profile)
        self.calls = 0
        self.duration = int(os.environ.get("WAYVLA_SCRIPTED_DURATION", "8"))

    def plan(self, observation: Observation, instruction: str | None = None, decoder: str = "block_ar") -> Plan:
        self.calls += 1
        t0 = time.perf_counter()
        s = np.asarray(observation.state[: self.profile.n_config], dtype=np.float64)
        phase = zlib.crc32((instruction or observation.instruction).encode()) % 7
        direction = 1.0 if (np.round(s[0] * 10) + phase) % 6 < 3 else -1.0
        wps = [Waypoint(q=np.clip(s + direction * 0.04 * (k + 1), -0.6, 0.6),
                        gripper_closed=np.array([k == 2, False]), duration=self.duration) for k in range(3)]
        passes = 1 + len(wps) if decoder == "block_ar" else 1 + len(wps) * self.profile.value_slots_per_block
        return Plan(waypoints=wps, ends=False, decoder=decoder, backbone_passes=passes,
                    pass_times_s=[(time.perf_counter() - t0) / passes] * passes)


class ScriptedExecutor:
    """Linear interpolation from the state to the waypoint over d steps, then holding it (D = 32)."""

    cameras = CAMERAS

    def __init__(self, profile: str) -> None:
        self.profile = get_profile(profile)

    def actions(self, observation: Observation, instruction: str | None, state: np.ndarray, waypoint: Waypoint,
                noise: np.ndarray | None = None) -> np.ndarray:
        goal = np.concatenate([waypoint.q, self.profile.gripper_widths(waypoint.gripper_closed)])
        frac = np.minimum(np.arange(1, self.profile.max_duration + 1) / waypoint.duration, 1.0)[:, None]
        actions = state + (goal - state) * frac
        fault = injected_fault()
        if fault == "error":
            raise RuntimeError("injected expert error (WAYVLA_STANDIN_FAULTS)")
        if fault == "nan":
            actions[0, 0] = np.nan
        return actions


def injected_fault() -> str:
    """'nan' or 'error' if that fault file is in $WAYVLA_STANDIN_FAULTS (it is consumed), else ''."""
    folder = os.environ.get("WAYVLA_STANDIN_FAULTS")
    if not folder:
        return ""
    for fault in ("nan", "error"):
        try:
            (Path(folder) / fault).unlink()
        except FileNotFoundError:
            continue
        return fault
    return ""


def make(roles: tuple[str, ...], profile: str, seed: int) -> dict[str, object]:
    out: dict[str, object] = {}
    if "planner" in roles:
        out["planner"] = ScriptedPlanner(profile)
    if "executor" in roles:
        out["executor"] = ScriptedExecutor(profile)
    return out
