"""Safety over DDS: a killed planner, stopped joint states and the enable service make the executor hold
smoothly and recover; no command is ever beyond the limits."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.ros_helpers import ros_test_node
from tests.support.stack import STANDIN, Recorder, call_set_bool, fake_sim, node, stop_all
from wayvla_ros.convert import seconds_from_stamp

TIMEOUT_S = 1.0
STALE_S = 0.1
DELIVERY_S = 0.3  # allowance for a DDS delivery delayed by a loaded machine


def _first(rec: Recorder, since: float, pred) -> tuple[float, object] | None:
    return next(((t, m) for t, m in rec.states if t >= since and pred(m)), None)


@pytest.mark.integration
# wall-clock behaviour of four processes on a shared 2-core machine: a neighbour's burst can starve them for
# a second; one rerun tells that from a broken stack, which fails both
@pytest.mark.flaky(reruns=1)
def test_killed_planner_stopped_joint_states_and_disable_hold_and_recover(tmp_path: Path) -> None:
    with ros_test_node() as (n, env):
        rec = Recorder(n)
        planner = node("wayvla_planner_node", "planner", [STANDIN], env, tmp_path / "planner.log")
        sim = fake_sim(env, tmp_path / "sim.log")
        executor = node("wayvla_executor_node", "executor",
                        [STANDIN, "replan_mode:=wait", f"planner_timeout_s:={TIMEOUT_S}",
                         f"stale_joint_state_s:={STALE_S}"], env, tmp_path / "executor.log")
        procs = [sim, planner, executor]
        try:
            assert rec.wait_for(lambda: "moving" in rec.phases(), timeout=60), executor.output()
            rec.spin(2.0)
            # --- kill the planner mid-episode (SIGKILL: no goodbye on the graph)
            planner.kill()  # returns once the process is gone
            kill_wall = time.time()
            t_kill = rec.states[-1][0]
            rec.wait_for(lambda: _first(rec, t_kill, lambda m: m.hold_reason == "planner_timeout"), timeout=10)
            hold = _first(rec, t_kill, lambda m: m.hold_reason == "planner_timeout")
            assert hold is not None, executor.output()[-2000:]
            # within 2 ticks of the planner timeout of the last request (executor clock) the executor holds: for
            # the timeout, or for a reason that outranks it and masks it meanwhile (stale joint states)
            hold_stamp = seconds_from_stamp(hold[1].header.stamp)
            last_req = max(seconds_from_stamp(m.header.stamp) for t, m in rec.requests if t <= hold[0])
            not_holding = [m for _, m in rec.states if m.phase != "holding"
                           and last_req + TIMEOUT_S < seconds_from_stamp(m.header.stamp) < hold_stamp]
            assert len(not_holding) <= 2, (hold_stamp - last_req, [m.phase for m in not_holding][:5])
            # between the kill and the hold, only plans asked for before the planner died were executed: the
            # one running and (wait mode: one request open at a time) at most one that was still in flight
            moving_ids = {m.request_id for t, m in rec.states if t_kill <= t <= hold[0] and m.phase == "moving"}
            asked_before_kill = {m.request_id for _, m in rec.requests
                                 if seconds_from_stamp(m.header.stamp) <= kill_wall}
            assert moving_ids <= asked_before_kill and len(moving_ids) <= 2, (moving_ids, asked_before_kill)
            rec.spin(1.0)
            c = np.array([q for t, q in rec.commands if t >= hold[0] + 0.5])
            assert np.ptp(c, axis=0).max() < 1e-9  # held still
            # --- a new planner: the executor resumes (it keeps asking while it holds)
            planner2 = node("wayvla_planner_node", "planner", [STANDIN], env, tmp_path / "planner2.log")
            procs.append(planner2)
            t_new = rec.states[-1][0]
            assert rec.wait_for(lambda: "moving" in rec.phases(t_new), timeout=60), executor.output()[-2000:]
            rec.spin(1.0)
            # --- stop the joint states
            call_set_bool(rec, "/fake_sim/publish", False)
            t_stop = rec.joint_states[-1][0]
            rec.spin(1.5)
            last_js = max(rec.joint_state_stamps)  # the last joint state sent (sender clock = executor clock)
            hold = _first(rec, t_stop, lambda m: m.phase == "holding" and m.hold_reason == "stale_joint_states")
            assert hold is not None
            # the executor ages a joint state from its receipt (robust to clock skew between hosts), so the hold
            # comes stale_joint_state_s + at most 2 ticks after the last state *arrived*; that arrival is unseen
            # here and a loaded 2-core machine delays deliveries by up to a few hundred ms, which the bound allows
            # (the exact 2-tick bound on a fake clock: test_executor_controller.py)
            hold_stamp = seconds_from_stamp(hold[1].header.stamp)
            assert hold_stamp - last_js <= STALE_S + 2 / 30 + DELIVERY_S, hold_stamp - last_js
            c = np.array([q for t, q in rec.commands if t >= hold[0] + 0.5])
            assert len(c) > 10 and np.ptp(c, axis=0).max() < 1e-9
            call_set_bool(rec, "/fake_sim/publish", True)
            t_back = rec.states[-1][0]
            assert rec.wait_for(lambda: "moving" in rec.phases(t_back), timeout=20)
            # --- ~/enable false: hold; true: resume
            call_set_bool(rec, "/executor/enable", False)
            t_off = rec.states[-1][0]
            rec.spin(1.0)
            assert _first(rec, t_off, lambda m: m.hold_reason == "disabled") is not None
            assert rec.phases()[-1] == "holding"
            call_set_bool(rec, "/executor/enable", True)
            t_on = rec.states[-1][0]
            assert rec.wait_for(lambda: "moving" in rec.phases(t_on), timeout=20)
            assert executor.proc.poll() is None
        finally:
            stop_all(procs)
    assert not rec.violations, rec.violations[:3]
    assert rec.states[-1][1].holds >= 3
