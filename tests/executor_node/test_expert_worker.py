"""The expert in a worker process: the 30 Hz control loop keeps ticking (and holds) while the worker is stalled
(SIGSTOP), killed (SIGKILL -> restart) or returns NaN; and the executor node runs its expert out of process.

The ROS-free tests run the real ``Controller`` in this thread at 30 Hz (wall clock) against a real ``ExpertWorker``
process loading a stub policy from a ``python:`` spec (this module's ``make_policy``): a robot that tracks the
command exactly, a planner that answers every request at once. A tick that waited on the worker would last as long
as the fault (>= 1 s); the loop's ticks must stay short and keep coming.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.fakes import HOME, LIMITS, PROFILE, plan_msg
from wayvla_core.control.controller import Controller, ControllerConfig
from wayvla_core.control.expert_worker import ExpertWorker, ExpertWorkerError, WorkerJob, WorkerSpec, raise_priority
from wayvla_core.control.validation import PlanLimits
from wayvla_core.types import Waypoint

SPEC = "python:tests.executor_node.test_expert_worker:make_policy"
DT = 1 / 30
NAN_D = 13  # a waypoint of this duration makes the stub expert answer NaN
SLOW_S = 0.12  # the stub expert's compute time: a job is in flight a good part of the time
TIMEOUT_S = 0.6
PLAN_LIMITS = PlanLimits(PROFILE.config_names, PROFILE.gripper_names, LIMITS.position_lo[:14],
                         LIMITS.position_hi[:14])
IMAGES = {c: np.zeros((8, 8, 3), dtype=np.uint8) for c in ("external", "left_wrist")}
MAX_TICK_S = 0.5  # a tick blocked on the worker would last the whole fault (>= TIMEOUT_S); a loaded machine may
# still preempt a 0.2 ms tick for tens of ms


class StubExpert:
    """Linear interpolation toward the waypoint over d steps (D = 32), after SLOW_S of "compute"; NaN actions for
    a waypoint of duration NAN_D."""

    cameras = ("external", "left_wrist")

    def actions(self, observation, instruction, state, waypoint: Waypoint, noise=None) -> np.ndarray:
        time.sleep(SLOW_S)
        if waypoint.duration == NAN_D:
            return np.full((32, 16), np.nan)
        goal = np.concatenate([waypoint.q, PROFILE.gripper_widths(waypoint.gripper_closed)])
        frac = np.minimum(np.arange(1, 33) / waypoint.duration, 1.0)[:, None]
        return state + (goal - state) * frac


def make_policy(roles: tuple[str, ...], profile: str, seed: int) -> dict[str, object]:
    return {r: StubExpert() for r in roles}


class LiveRig:
    """Controller + ExpertWorker + a perfectly tracking robot + an instant planner, ticked at 30 Hz in real time."""

    def __init__(self, worker: ExpertWorker, d: int = 6) -> None:
        self.worker = worker
        self.ctl = Controller(ControllerConfig(dt=DT, replan_mode="overlap", stale_joint_state_s=0.5,
                                               planner_timeout_s=5.0), LIMITS, PLAN_LIMITS, self._submit)
        self.q = HOME.copy()
        self.d = d
        self.ticks: list[tuple[float, float, str, str]] = []  # (start, duration, phase, hold reason)
        self.log: list[str] = []
        self.submitted_at = -1.0  # perf_counter of the last job handed to the worker

    def _submit(self, job):
        self.submitted_at = time.perf_counter()
        return self.worker.submit(WorkerJob(IMAGES, "test", job.state, job.waypoint))

    def plan(self) -> object:
        qs = [np.clip(self.q[:14] + 0.02 * (i + 1), -1.0, 1.0) for i in range(3)]
        return plan_msg(qs, [self.d] * 3)

    def run(self, seconds: float, until=None) -> bool:
        end = time.monotonic() + seconds
        nxt = time.monotonic()
        while time.monotonic() < end:
            nxt += DT
            t0 = time.perf_counter()
            self.ctl.on_joint_state(self.q, stamp_s=t0)
            out = self.ctl.tick()
            if out.request_id is not None:
                self.ctl.on_plan(self.plan(), out.request_id)
            if out.command is not None:
                self.q = out.command.copy()
            self.ticks.append((t0, time.perf_counter() - t0, out.status.phase, out.status.hold_reason))
            self.log += out.log
            if until is not None and until():
                return True
            time.sleep(max(0.0, nxt - time.monotonic()))
        return until() if until is not None else True

    def phases_since(self, t: float) -> list[str]:
        return [ph for s, _, ph, _ in self.ticks if s >= t]

    def check_loop(self, since: float) -> None:
        """Every tick short, and the ticks kept coming at (about) 30 Hz."""
        ticks = [(s, dur) for s, dur, _, _ in self.ticks if s >= since]
        assert ticks
        worst = max(dur for _, dur in ticks)
        assert worst < MAX_TICK_S, f"a tick took {worst:.3f} s: the loop waited on the worker"
        span = ticks[-1][0] - ticks[0][0]
        assert len(ticks) >= 0.6 * span / DT, (len(ticks), span)  # a generous margin for a loaded machine


@pytest.fixture
def worker():
    w = ExpertWorker(WorkerSpec(SPEC, nice=5), timeout_s=TIMEOUT_S, start_timeout_s=60.0, log=lambda _: None)
    w.start()
    yield w
    w.close()


def _in_flight(rig: LiveRig) -> bool:
    f = rig.ctl.future
    return f is not None and not f.done()


def test_a_stalled_worker_is_a_hold_with_a_reason_and_a_restart(worker):
    rig = LiveRig(worker)
    assert rig.run(20, until=lambda: "moving" in rig.phases_since(0)), rig.log
    assert rig.run(5, until=lambda: _in_flight(rig))
    pid = worker.pid
    t_stop = time.perf_counter()
    os.kill(pid, signal.SIGSTOP)
    try:
        held = rig.run(3 * TIMEOUT_S + 5, until=lambda: any(r == "expert_error" for s, _, p, r in rig.ticks
                                                              if s >= t_stop))
    finally:
        with contextlib.suppress(ProcessLookupError):  # undoes a failed test's stop; the worker is gone otherwise
            os.kill(pid, signal.SIGCONT)
    assert held, rig.log[-5:]
    assert any("stalled" in line for line in rig.log), rig.log
    rig.check_loop(t_stop)
    t_hold = time.perf_counter()
    assert rig.run(30, until=lambda: "moving" in rig.phases_since(t_hold)), (worker.stats, rig.log[-5:])
    assert worker.pid != pid and worker.stats.started == 2 and worker.stats.stalls == 1
    rig.check_loop(t_stop)


def test_a_killed_worker_is_a_hold_and_a_restart(worker):
    rig = LiveRig(worker)
    assert rig.run(20, until=lambda: "moving" in rig.phases_since(0)), rig.log
    # killed early in a job's SLOW_S of compute: a job near its end may have its answer in the pipe already, and a
    # death seen while idle is a restart with nothing lost, no hold (CI saw that once)
    assert rig.run(5, until=lambda: _in_flight(rig) and time.perf_counter() - rig.submitted_at < SLOW_S / 3)
    pid = worker.pid
    t_kill = time.perf_counter()
    os.kill(pid, signal.SIGKILL)
    assert rig.run(10, until=lambda: any(r == "expert_error" for s, _, p, r in rig.ticks if s >= t_kill)), rig.log
    assert any("died" in line for line in rig.log), rig.log
    t_hold = time.perf_counter()
    assert rig.run(30, until=lambda: "moving" in rig.phases_since(t_hold)), (worker.stats, rig.log[-5:])
    assert worker.pid != pid and worker.stats.deaths == 1
    rig.check_loop(t_kill)
    assert rig.ctl.unsafe_commands == 0  # no command beyond the limits across the fault


def test_nan_actions_from_the_worker_are_a_hold(worker):
    rig = LiveRig(worker, d=NAN_D)
    t0 = time.perf_counter()
    assert rig.run(20, until=lambda: any(r == "nan_action" for s, _, p, r in rig.ticks)), rig.log
    assert "moving" not in rig.phases_since(t0)  # nothing of a NaN chunk is ever sent
    rig.d = 6  # the next plans are fine: the loop recovers
    t1 = time.perf_counter()
    assert rig.run(20, until=lambda: "moving" in rig.phases_since(t1)), rig.log[-5:]
    rig.check_loop(t0)
    assert worker.stats.started == 1  # NaN is an answer: no restart


def test_a_policy_that_cannot_load_fails_at_start_with_its_reason():
    w = ExpertWorker(WorkerSpec("python:no_such_module_here:make"), start_timeout_s=60.0, log=lambda _: None)
    try:
        with pytest.raises(ExpertWorkerError, match="no_such_module_here"):
            w.start()
        fut = w.submit(WorkerJob(IMAGES, "x", HOME, Waypoint(HOME[:14], np.zeros(2, bool), 5)))
        assert isinstance(fut.exception(timeout=1), ExpertWorkerError)
    finally:
        w.close()


def test_the_worker_runs_below_the_control_loop(worker):
    assert worker.info["nice"] >= os.nice(0) + 5  # the worker lowered its own priority
    assert isinstance(raise_priority(0, 0), str)


@pytest.mark.integration
@pytest.mark.flaky(reruns=1)  # four processes on a shared 2-core machine: a neighbour's burst can starve them
def test_executor_node_keeps_ticking_and_holds_while_its_worker_is_stopped(tmp_path: Path) -> None:
    """Over DDS: the executor node's expert is a child process; SIGSTOP it and the node's ExecutorState stream
    goes on at 30 Hz, holding for the stall, and it moves again after the restart."""
    from tests.support.ros_helpers import ros_test_node
    from tests.support.stack import STANDIN, Recorder, fake_sim, node, stop_all

    with ros_test_node() as (n, env):
        rec = Recorder(n)
        planner = node("wayvla_planner_node", "planner", [STANDIN], env, tmp_path / "planner.log")
        sim = fake_sim(env, tmp_path / "sim.log")
        executor = node("wayvla_executor_node", "executor", [STANDIN, "replan_mode:=overlap",
                                                              "expert_timeout_s:=0.5"], env, tmp_path / "executor.log")
        procs = [sim, planner, executor]
        try:
            assert rec.wait_for(lambda: "moving" in rec.phases(), timeout=60), executor.output()
            workers = [int(p) for p in re.findall(r"expert worker pid (\d+) ready", executor.output())]
            assert workers, f"the executor names no expert worker; {executor.output()[-2000:]}"
            t_stop = rec.states[-1][0]
            os.kill(workers[0], signal.SIGSTOP)
            try:
                assert rec.wait_for(lambda: any(m.hold_reason == "expert_error" for t, m in rec.states
                                                if t >= t_stop), timeout=15), executor.output()[-3000:]
            finally:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(workers[0], signal.SIGCONT)
            t_hold = rec.states[-1][0]
            assert rec.wait_for(lambda: any(m.phase == "moving" for t, m in rec.states if t >= t_hold),
                                timeout=60), executor.output()[-3000:]
            stamps = np.array([t for t, _ in rec.states if t >= t_stop])
            gaps = np.diff(stamps)
            assert gaps.max() < 0.5, gaps.max()  # the stream never stopped for the stall
            assert "stalled" in executor.output()
        finally:
            stop_all(procs)


def test_a_worker_asked_to_compile_compiles_its_expert_before_it_is_ready():
    """WorkerSpec.compile (the node's expert_compile): the warm-up call compiles the model's Euler step, the ready
    info says so, and its answer is the eager worker's (same weights, same seed, same noise)."""
    answers, statuses = [], []
    for compile_ in ("step", "eager"):
        w = ExpertWorker(WorkerSpec("random:tiny:ngm", compile=compile_), start_timeout_s=170.0, log=lambda _: None)
        try:
            info = w.start()
            statuses.append(info["compiled"])
            job = WorkerJob({c: np.full((32, 32, 3), 90, np.uint8) for c in info["cameras"]}, "go", HOME,
                            Waypoint(HOME[:14] + 0.1, np.array([True, False]), 6))
            answers.append(w.submit(job).result(60).actions)
        finally:
            w.close()
    assert statuses[0].startswith("compiled for x (1, 32, 16)"), statuses[0]
    assert statuses[1] == "eager (not asked to compile)"
    assert answers[0].shape == (32, 16)
    np.testing.assert_allclose(answers[0], answers[1], atol=1e-5, rtol=0)
