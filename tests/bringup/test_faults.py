"""Faults of the whole stack over real DDS: sim bridge + planner + executor as real processes (the stand-in policy,
`python:wayvla_ros.standin_policy:make`, so no model decides the timing), each fault injected while the arms move.

- a NaN expert output: nothing of it is sent, the executor holds and the plan asked for after it is the one run;
  the same for an expert that raises;
- the planner killed (SIGKILL) and restarted mid-plan: the hold comes within 2 ticks of the planner timeout, and the
  arms resume on the restarted planner's first answer (issue 25, defect 1: that answer used to be thrown away);
- the executor killed and restarted: the sim holds its last command meanwhile, and the new executor starts from
  where the robot is (no jump);
- a sim reset mid-segment: a tracking_error hold, the command brought to the robot within the limits, then a plan
  asked for after the reset;
- a checkpoint truncated, or of another model: the node exits 2 with one line naming the file and the mismatch.

The stack is started once for the module (15-30 s on 2 shared cores) and every test leaves it moving.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.support.fakes import LIMITS
from tests.support.ros_helpers import NodeProcess, ros_test_node
from tests.support.stack import DT, STANDIN, Recorder, node, stop_all
from wayvla_core.policy_spec import default_checkpoint
from wayvla_msgs.msg import ExecutorState
from wayvla_msgs.srv import ResetTask
from wayvla_ros.convert import seconds_from_stamp

SIM = ["image_size:=32", "camera_rate_hz:=10.0", "cameras:=[external,left_wrist]"]
TIMEOUT_S = 1.0
# stale_joint_state_s above the default: a loaded 2-core machine delays joint states by ~100 ms now and then, and
# these tests are about other holds
EXECUTOR = [STANDIN, "replan_mode:=wait", f"planner_timeout_s:={TIMEOUT_S}", "stale_joint_state_s:=0.3"]


class Stack:
    def __init__(self, n, env: dict[str, str], tmp: Path) -> None:
        self.node, self.tmp = n, tmp
        self.rec = Recorder(n)
        self.faults = tmp / "faults"  # the stand-in expert's fault files
        self.faults.mkdir()
        self.env = dict(env, WAYVLA_STANDIN_FAULTS=str(self.faults))
        self.procs: dict[str, NodeProcess] = {}
        self.starts = 0

    def start(self, name: str) -> None:
        self.starts += 1
        log = self.tmp / f"{name}{self.starts}.log"
        if name == "sim":
            self.procs[name] = node("wayvla_sim_bridge", "sim_bridge", SIM, self.env, log)
        elif name == "planner":
            self.procs[name] = node("wayvla_planner_node", "planner", [STANDIN], self.env, log)
        else:
            self.procs[name] = node("wayvla_executor_node", "executor", EXECUTOR, self.env, log)

    def logs(self) -> str:
        return "\n".join(f"--- {k}\n{p.output()[-2500:]}" for k, p in self.procs.items())

    def now(self) -> float:
        return time.monotonic()

    def states(self, since: float) -> list[tuple[float, ExecutorState]]:
        return [(t, m) for t, m in self.rec.states if t >= since]

    def first(self, since: float, pred) -> tuple[float, ExecutorState] | None:
        return next(((t, m) for t, m in self.rec.states if t >= since and pred(m)), None)

    def wait_first(self, since: float, pred, timeout: float, then_s: float = 0.3) -> tuple[float, ExecutorState]:
        """The first state since `since` that `pred` holds for; then `then_s` more of spinning, so that the messages
        of the other topics sent before it have arrived too (on a loaded machine they come in any order)."""
        self.rec.wait_for(lambda: self.first(since, pred) is not None, timeout=timeout)
        found = self.first(since, pred)
        assert found is not None, self.logs()
        self.rec.spin(then_s)
        return found

    def settle(self, timeout: float = 30.0) -> None:
        """Until the arms have moved for a second without a hold (the stand-in's first plans pull the arms from
        the home pose into its sweep, which can be a tracking error)."""
        def calm() -> bool:
            recent = self.states(self.now() - 1.0)
            return len(recent) > 20 and "moving" in [m.phase for _, m in recent] \
                and all(m.phase != "holding" for _, m in recent)
        assert self.rec.wait_for(calm, timeout=timeout), self.logs()

    def moving_mid_segment(self, timeout: float = 10.0) -> tuple[float, ExecutorState]:
        """Wait for a tick early in a segment (the request for the next plan is not out yet)."""
        return self.wait_first(self.now(), lambda m: m.phase == "moving" and 1 <= m.segment_tick <= 3, timeout,
                               then_s=0.0)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with ros_test_node() as (n, env):
        s = Stack(n, env, tmp_path_factory.mktemp("faults"))
        for name in ("sim", "planner", "executor"):
            s.start(name)
        try:
            assert s.rec.wait_for(lambda: "moving" in s.rec.phases(), timeout=90), s.logs()
            # the tests read plans and requests too: each topic heard before the first fault (a CI run once saw no
            # plan at all in the first test: this node's match to the planner lagged the executor's)
            assert not (silent := s.rec.wait_heard_all(timeout=30)), (silent, s.logs())
            yield s
        finally:
            stop_all(list(s.procs.values()))
    assert not s.rec.violations, s.rec.violations[:3]


def commands_between(s: Stack, t0: float, t1: float) -> np.ndarray:
    return np.array([q for t, q in s.rec.commands if t0 <= t <= t1])


@pytest.mark.integration
def test_a_nan_expert_output_is_never_sent_and_the_plan_asked_for_after_it_runs(stack: Stack) -> None:
    s = stack
    s.settle()
    (s.faults / "nan").touch()  # the expert's next call returns a non-finite action
    t_hold, hold = s.wait_first(s.now(), lambda m: m.hold_reason == "nan_action", timeout=10)
    t_move, moving = s.wait_first(t_hold, lambda m: m.phase == "moving", timeout=15)
    assert not (s.faults / "nan").exists()
    assert "unusable actions" in s.procs["executor"].output()
    # nothing of the NaN segment was sent: its plan never became `moving`, and the commands of the holding ticks
    # (matched by their tick stamps) are finite and only brake the previous motion: no joint faster than in the tick
    # before the hold, none against its direction (the arms may still be moving when a fast expert answers NaN)
    # (receipt order across topics is not the executor's order on a loaded machine: its stamps and ids are)
    hold_stamp = seconds_from_stamp(hold.header.stamp)
    nan_plan = max(m.request_id for _, m in s.rec.requests if seconds_from_stamp(m.header.stamp) < hold_stamp)
    assert not [m for t, m in s.rec.states if m.phase == "moving" and m.request_id == nan_plan]
    hold_stamps = {seconds_from_stamp(m.header.stamp) for t, m in s.rec.states
                   if t_hold <= t < t_move and m.phase == "holding"}
    held = np.array([q for st, q in s.rec.command_stamps if st in hold_stamps])
    prev, before = [q for st, q in s.rec.command_stamps if st < min(hold_stamps)][-2:]
    assert len(held) and np.all(np.isfinite(held))
    steps = np.abs(np.diff(np.vstack([before, held]), axis=0))
    assert np.all(steps <= 1.2 * np.abs(before - prev) + 1e-3), (steps.max(axis=1), np.abs(before - prev).max())
    assert np.all((held - before) * np.sign(before - prev) >= -1e-3)
    assert not s.rec.violations, s.rec.violations[:3]
    # the plan that ended the hold (the first one answered after it) is the one executed
    answered = sorted((m for _, m in s.rec.plans if m.request_id > nan_plan and len(m.waypoints) > 0),
                      key=lambda m: m.request_id)
    assert answered and moving.request_id == answered[0].request_id, (
        moving.request_id, nan_plan, [(m.request_id, len(m.waypoints)) for _, m in s.rec.plans][-8:],
        [(m.phase, m.request_id, m.hold_reason) for t, m in s.rec.states if t >= t_hold - 0.5][:40])


@pytest.mark.integration
def test_a_failed_expert_holds_and_the_plan_asked_for_after_it_runs(stack: Stack) -> None:
    s = stack
    s.settle()
    (s.faults / "error").touch()  # the expert's next call raises
    t_hold, hold = s.wait_first(s.now(), lambda m: m.hold_reason == "expert_error", timeout=10)
    _, moving = s.wait_first(t_hold, lambda m: m.phase == "moving", timeout=15)
    assert "injected expert error" in s.procs["executor"].output()
    hold_stamp = seconds_from_stamp(hold.header.stamp)
    failed = max(m.request_id for _, m in s.rec.requests if seconds_from_stamp(m.header.stamp) < hold_stamp)
    answered = sorted((m.request_id for _, m in s.rec.plans if m.request_id > failed and len(m.waypoints) > 0))
    assert answered and moving.request_id == answered[0], (moving.request_id, answered)


@pytest.mark.integration
def test_the_planner_killed_and_restarted_mid_plan(stack: Stack) -> None:
    s = stack
    s.settle()
    s.moving_mid_segment()
    s.procs["planner"].kill()  # SIGKILL: no goodbye on the graph
    t_kill = s.now()
    t_hold, hold = s.wait_first(t_kill, lambda m: m.phase == "holding", timeout=10)
    assert hold.hold_reason == "planner_timeout", (hold.hold_reason, s.logs())
    # within 2 ticks of the planner timeout of the last request (the executor's clock: its stamps)
    hold_stamp = seconds_from_stamp(hold.header.stamp)
    stamps = [seconds_from_stamp(m.header.stamp) for _, m in s.rec.requests]
    last_req = max(st for st in stamps if st < hold_stamp)
    late = [m for _, m in s.rec.states if m.phase != "holding"
            and last_req + TIMEOUT_S < seconds_from_stamp(m.header.stamp) < hold_stamp]
    assert len(late) <= 2 and hold_stamp - last_req > TIMEOUT_S, (hold_stamp - last_req, len(late))
    s.rec.spin(TIMEOUT_S + 0.3)  # it keeps asking while it holds
    assert any(seconds_from_stamp(m.header.stamp) > hold_stamp for _, m in s.rec.requests)
    held = commands_between(s, t_hold + 0.3, s.now())
    assert len(held) > 10 and np.ptp(held, axis=0).max() < 1e-6
    s.start("planner")
    t_restart = s.now()
    t_move, moving = s.wait_first(t_restart, lambda m: m.phase == "moving", timeout=60)
    # the restarted planner's first answer with waypoints ends the hold and moves the arms. What the executor took is
    # read from its log ("plan N: K waypoints"): this test's recorder may discover the new planner only after its
    # first answers (a volatile topic keeps nothing for a late reader), the executor is the one they were for. (A
    # planner asked before its sensors have arrived answers with an empty plan, which the executor takes as "ask
    # again".)
    first, deadline = None, time.monotonic() + 3.0
    while first is None and time.monotonic() < deadline:  # the tick logs after it publishes its state
        log = s.procs["executor"].output()
        taken = re.findall(r"plan (\d+): (\d+) waypoints", log[log.rindex("holding: planner_timeout"):])
        first = next((int(rid) for rid, n in taken if int(n) > 0), None)
        s.rec.spin(0.1)
    assert first is not None and moving.request_id == first, (moving.request_id, taken, s.logs())
    move_stamp = seconds_from_stamp(moving.header.stamp)
    assert not [m for _, m in s.rec.requests
                if m.request_id > moving.request_id and seconds_from_stamp(m.header.stamp) < move_stamp]


@pytest.mark.integration
def test_the_executor_restarted_the_sim_holds_its_last_command_and_nothing_jumps(stack: Stack) -> None:
    s = stack
    s.settle()
    s.moving_mid_segment()
    t_kill = time.monotonic()
    s.procs["executor"].kill()
    s.rec.spin(1.8)  # the commands in flight arrive, the robot settles
    # every command so far is the old executor's (by count, not by receive time: a loaded test node drains its
    # queue late, and an old command received after a fixed wait once passed for the new executor's first)
    n_old = len(s.rec.commands)
    last = s.rec.commands[-1][1]
    # the sim holds the last command: the robot settles there and stays
    js = np.array([q for t, q in s.rec.joint_states if t >= t_kill + 0.7])
    assert len(js) > 20, len(js)
    assert np.abs(js[:, :14] - last[:14]).max() < 0.05, np.abs(js[:, :14] - last[:14]).max()
    assert np.ptp(js[:, :14], axis=0).max() < 2e-3, np.ptp(js[:, :14], axis=0).max()
    s.start("executor")
    t_restart = s.now()
    s.wait_first(t_restart, lambda m: m.phase == "moving", timeout=60)
    s.rec.spin(1.0)
    new = s.rec.commands[n_old:]
    assert new, s.logs()
    # the new executor's first command is where the robot is (its last command), not a step away from it
    assert np.abs(new[0][1][:14] - last[:14]).max() < 0.05, np.abs(new[0][1][:14] - last[:14]).max()
    steps = np.abs(np.diff(np.array([q for _, q in new]), axis=0))
    assert np.all(steps <= LIMITS.velocity * DT * 3 + 1e-9)  # a tick, or two that a loaded machine merged
    # and the robot moved smoothly through the reconnect (joint states at 100 Hz)
    jt = [(t, q) for t, q in s.rec.joint_states if t >= t_kill]
    dq = np.abs(np.diff(np.array([q for _, q in jt]), axis=0))[:, :14]
    assert dq.max() < 0.1, dq.max()


@pytest.mark.integration
def test_a_sim_reset_mid_segment_holds_for_the_tracking_error_then_replans(stack: Stack) -> None:
    s = stack
    s.settle()
    cli = s.node.create_client(ResetTask, "/sim/reset")
    assert cli.wait_for_service(timeout_sec=20)
    s.moving_mid_segment()
    t_reset = s.now()
    before = s.rec.requests[-1][1].request_id  # the newest request before the reset (this executor's ids)
    fut = cli.call_async(ResetTask.Request(task="pepper_banana", seed=0))
    assert s.rec.wait_for(fut.done, timeout=10) and fut.result().success
    # the robot is back in the home pose, far from the command: a tracking_error hold
    t_hold, hold = s.wait_first(t_reset, lambda m: m.phase == "holding", timeout=5)
    assert hold.hold_reason == "tracking_error", hold.hold_reason
    t_move, moving = s.wait_first(t_hold, lambda m: m.phase == "moving", timeout=20)
    # then a plan asked for after the reset, from where the robot now is
    hold_stamp = seconds_from_stamp(hold.header.stamp)
    asked_after = [m.request_id for _, m in s.rec.requests if seconds_from_stamp(m.header.stamp) >= hold_stamp]
    assert moving.request_id > before and moving.request_id in asked_after, (moving.request_id, before, asked_after)
    assert not s.rec.violations, s.rec.violations[:3]


def _broken_checkpoints(tmp: Path) -> dict[str, Path]:
    src = default_checkpoint()
    assert src is not None, "no bundled checkpoint"
    truncated, other = tmp / "truncated", tmp / "other_model"
    for d in (truncated, other):
        shutil.copytree(src, d)
    w = truncated / "model.safetensors"
    with open(w, "r+b") as f:
        f.truncate(os.path.getsize(w) // 2)  # an interrupted copy
    cfg = json.loads((other / "config.json").read_text())
    cfg["model"]["backbone"]["mlp_dim"] += 64  # config.json of another model than the weights
    (other / "config.json").write_text(json.dumps(cfg))
    return {"truncated": truncated, "other_model": other}


@pytest.mark.integration
def test_a_truncated_checkpoint_or_one_of_another_model_exits_2_naming_the_file_and_the_mismatch(
        tmp_path: Path) -> None:
    ckpts = _broken_checkpoints(tmp_path)
    with ros_test_node() as (_, env):  # a domain of their own
        procs = {"truncated": node("wayvla_executor_node", "executor", [f"checkpoint:={ckpts['truncated']}"], env,
                                   tmp_path / "executor.log"),
                 "other_model": node("wayvla_planner_node", "planner", [f"checkpoint:={ckpts['other_model']}"],
                                     env, tmp_path / "planner.log")}
        try:
            rcs = {k: p.proc.wait(timeout=90) for k, p in procs.items()}
        finally:
            stop_all(list(procs.values()))
    out = {k: p.output() for k, p in procs.items()}
    assert rcs == {"truncated": 2, "other_model": 2}, (rcs, out)
    weights = ckpts["truncated"] / "model.safetensors"
    size = weights.stat().st_size
    assert f"{weights} is corrupted: truncated to {size} bytes, its header describes {2 * size}" in out["truncated"] \
        or f"its header describes {2 * size + 1}" in out["truncated"], out["truncated"]
    assert f"{ckpts['other_model'] / 'model.safetensors'}: key " in out["other_model"]
    assert "in the checkpoint but" in out["other_model"] and "config.json describes config" in out["other_model"]
    for text in out.values():
        assert "[FATAL] parameter 'checkpoint':" in text and "Traceback" not in text, text
