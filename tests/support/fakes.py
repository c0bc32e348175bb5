"""Deterministic stand-ins for unit tests of the executor logic (no ROS, no model)."""

from __future__ import annotations

from concurrent.futures import Future
from types import SimpleNamespace

import numpy as np

from wayvla_core.control.controller import ExpertJob, ExpertResult
from wayvla_core.profiles import get_profile

PROFILE = get_profile("dual_arm")
LIMITS = PROFILE.limits()
NAMES = list(PROFILE.config_names)
GRIPPERS = list(PROFILE.gripper_names)
HOME = np.concatenate([np.zeros(14), np.full(2, 0.085)])


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class FakeExpert:
    """Linear interpolation from the job's state to the waypoint over d steps, then holds; done after `delay` ticks."""

    def __init__(self, delay_ticks: int = 0, nan: bool = False) -> None:
        self.delay_ticks = delay_ticks
        self.nan = nan
        self.pending: list[tuple[int, ExpertJob, Future]] = []
        self.jobs: list[ExpertJob] = []

    def submit(self, job: ExpertJob) -> Future:
        fut: Future = Future()
        self.jobs.append(job)
        self.pending.append((self.delay_ticks, job, fut))
        if self.delay_ticks == 0:
            self.advance()
        return fut

    def advance(self) -> None:
        keep = []
        for left, job, fut in self.pending:
            if left <= 0:
                fut.set_result(ExpertResult(self.actions(job), latency_ms=self.delay_ticks * 1000 / 30))
            else:
                keep.append((left - 1, job, fut))
        self.pending = keep

    def actions(self, job: ExpertJob) -> np.ndarray:
        goal = np.concatenate([job.waypoint.q, PROFILE.gripper_widths(job.waypoint.gripper_closed)])
        d = job.waypoint.duration
        a = job.state + (goal - job.state) * np.minimum(np.arange(1, 33) / d, 1.0)[:, None]
        if self.nan:
            a[3, 2] = np.nan
        return a


def plan_msg(qs: list[np.ndarray], durations: list[int], ends: bool = False, names: list[str] | None = None,
             grippers: list[str] | None = None, closed: list[list[bool]] | None = None) -> SimpleNamespace:
    """A WaypointPlan-shaped object."""
    wps = [SimpleNamespace(q=list(map(float, q)), gripper_closed=(closed[i] if closed else [False, False]),
                           duration=d) for i, (q, d) in enumerate(zip(qs, durations, strict=True))]
    return SimpleNamespace(joint_names=names or NAMES, gripper_names=grippers or GRIPPERS, waypoints=wps,
                           ends_plan=ends, decoder="block_ar", backbone_passes=len(qs) + 1)


def ramp_plan(start: np.ndarray, k: int = 3, step: float = 0.05, d: int = 6) -> SimpleNamespace:
    """k waypoints moving every joint by `step` rad each, `d` ticks apart."""
    return plan_msg([start[:14] + step * (i + 1) for i in range(k)], [d] * k)
