"""A plan that ends a hold is executed, whatever held the arms (fake clock, no ROS).

Each test holds the controller for one reason, lets a plan arrive while it holds (or, for a tracking error, right
after it), ends the hold and checks that this plan is the one that moves the arms: the phase reaches `moving` with
that plan's request id, and no other request goes out before it does. The planner here answers only when told,
as a restarted or a slow planner does; the project's other tests use planners that answer every request, which
hid plans thrown away on leaving a hold (issue 25, defect 1).
"""

from __future__ import annotations

from concurrent.futures import Future

import numpy as np

from tests.support.fakes import HOME, LIMITS, PROFILE, FakeClock, FakeExpert, ramp_plan
from wayvla_core.control.controller import Controller, ControllerConfig, ExpertJob
from wayvla_core.control.validation import PlanLimits

DT = 1 / 30
PLAN_LIMITS = PlanLimits(PROFILE.config_names, PROFILE.gripper_names, LIMITS.position_lo[:14],
                         LIMITS.position_hi[:14])


class Rig:
    """Controller + fake expert + a robot that follows the command; the planner answers when `answer` is called."""

    def __init__(self, mode: str = "wait", **cfg) -> None:
        self.clock = FakeClock()
        self.expert = FakeExpert(0)
        self.expert_fails = False
        self.ctl = Controller(ControllerConfig(dt=DT, replan_mode=mode, **cfg), LIMITS, PLAN_LIMITS, self._submit,
                              clock=self.clock)
        self.q = HOME.copy()
        self.requests: list[int] = []
        self.ticks: list[tuple[str, int, str, int | None]] = []  # (phase, moving request id, hold reason, request)
        self.commands: list[np.ndarray] = []
        self.joint_states = True  # publish joint states
        self.stamps_advance = True  # False: a stopped sim (messages arrive, their stamp does not move)
        self.stamp = self.clock.t

    def _submit(self, job: ExpertJob) -> Future:
        if self.expert_fails:
            fut: Future = Future()
            fut.set_exception(RuntimeError("the expert's worker died"))
            return fut
        return self.expert.submit(job)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.clock.t += DT
            if self.stamps_advance:
                self.stamp = self.clock.t
            if self.joint_states:
                self.ctl.on_joint_state(self.q, stamp_s=self.stamp)
            out = self.ctl.tick()
            if out.request_id is not None:
                self.requests.append(out.request_id)
            if out.command is not None:
                self.commands.append(out.command)
                self.q = out.command.copy()
            st = out.status
            self.ticks.append((st.phase, st.request_id if st.phase == "moving" else 0, st.hold_reason, out.request_id))

    def answer(self, request_id: int | None = None) -> int:
        """The planner answers `request_id` (default: the newest request) with a plan from the measured state."""
        rid = self.requests[-1] if request_id is None else request_id
        assert self.ctl.on_plan(ramp_plan(self.q), rid) is None
        return rid

    def answer_all_until_moving(self, timeout_ticks: int = 60) -> None:
        for _ in range(timeout_ticks):
            if self.requests and self.requests[-1] in self.ctl.sent_ids:
                self.answer()
            self.step()
            if self.ticks[-1][0] == "moving":
                return
        raise AssertionError(f"never moving: {self.phases()}")

    def step_until(self, pred, timeout_ticks: int = 200) -> None:
        for _ in range(timeout_ticks):
            self.step()
            if pred(self.ticks[-1]):
                return
        raise AssertionError(f"not reached in {timeout_ticks} ticks: {self.phases()[-40:]}")

    def phases(self) -> list[str]:
        return [t[0] for t in self.ticks]

    def hold_reason(self) -> str:
        return self.ticks[-1][2]


def assert_executes(rig: Rig, rid: int, within_ticks: int = 10) -> None:
    """Plan `rid` moves the arms within `within_ticks`, and no request goes out before it does."""
    start = len(rig.ticks)
    n_req = len(rig.requests)
    for _ in range(within_ticks):
        rig.step()
        phase, moving_id, _, request = rig.ticks[-1]
        if phase == "moving":
            assert moving_id == rid, (moving_id, rid, rig.ticks[start:])
            assert len(rig.requests) == n_req, f"asked again ({rig.requests[n_req:]}) instead of executing plan {rid}"
            break
    else:
        raise AssertionError(f"plan {rid} never executed: {rig.ticks[start:]}; requests {rig.requests}")
    # and the arms follow it: the command moves toward the plan's first waypoint (every joint +0.05 rad)
    rig.step(5)
    assert rig.commands[-1][:14].mean() > rig.commands[-6][:14].mean()
    steps = np.abs(np.diff(np.asarray(rig.commands), axis=0))
    assert np.all(steps <= LIMITS.velocity * DT * 1.01 + 1e-9)


def test_the_plan_that_ends_a_planner_timeout_is_executed() -> None:
    # The reproduction: the planner dies, the executor holds and keeps asking; a restarted planner answers
    # the newest request once. That answer used to be thrown away ("resuming with a new plan") and asked again.
    rig = Rig(planner_timeout_s=0.5)
    rig.answer_all_until_moving()
    rig.step_until(lambda t: t[2] == "planner_timeout", timeout_ticks=60)  # no answer to the receding request
    rig.step(20)
    assert len(rig.requests) >= 3  # it keeps asking while it holds
    rid = rig.answer()
    assert_executes(rig, rid)


def test_the_plan_that_arrives_during_a_joint_state_gap_is_executed() -> None:
    # start-up: the first request is out, no plan is active, the joint states stop; the answer arrives during
    # the hold and is executed when they come back (it used to be dropped because no plan was active)
    rig = Rig()
    rig.step(2)
    assert rig.requests == [1]
    rig.joint_states = False
    rig.step_until(lambda t: t[2] == "stale_joint_states", timeout_ticks=10)
    rid = rig.answer()
    rig.step(3)
    rig.joint_states = True
    assert_executes(rig, rid)


def test_the_plan_that_arrives_while_the_sim_is_stopped_is_executed() -> None:
    # the same at start-up with the sim paused (joint states keep arriving, their stamp does not move)
    rig = Rig()
    rig.step(2)
    rig.stamps_advance = False
    rig.step_until(lambda t: t[2] == "stopped_sim", timeout_ticks=10)
    rid = rig.answer()
    rig.step(3)
    rig.stamps_advance = True
    assert_executes(rig, rid)


def test_the_plan_that_ends_a_tracking_error_hold_is_executed_and_an_older_one_is_not() -> None:
    # overlap mode: a request is open while the arms move; the robot is moved far away (a sim reset): the open
    # request's answer (planned before the move) is not executed, the plan asked for from where the robot now is is
    rig = Rig("overlap", resync_threshold=0.3)
    rig.answer_all_until_moving()
    rig.step_until(lambda t: t[3] is not None, timeout_ticks=30)  # the receding-horizon request goes out
    stale = rig.requests[-1]
    rig.q = HOME.copy()
    rig.q[:14] = 0.6  # moved by a reset
    robot = rig.q.copy()
    rig.step()
    assert rig.hold_reason() == "tracking_error"
    assert rig.ctl.on_plan(ramp_plan(HOME), stale) is None  # the old answer arrives during the hold
    for _ in range(60):
        rig.q = robot.copy()  # the robot stays where it is while the command comes to it
        rig.step()
        if rig.ticks[-1][0] != "holding":
            break
    assert rig.requests[-1] > stale and rig.requests[-1] in rig.ctl.sent_ids  # asked from the new state
    rid = rig.answer()
    assert_executes(rig, rid)


def test_the_plan_that_arrives_while_disabled_is_executed_when_enabled() -> None:
    # wait mode, between two plans: ~/enable false; the open request's answer arrives while disabled (it used to
    # be ignored, the requests forgotten at the hold); enabled again, the arms run it without asking again
    rig = Rig()
    rig.answer_all_until_moving()
    rig.step_until(lambda t: t[0] == "waiting_plan", timeout_ticks=30)
    rig.ctl.set_enabled(False)
    rig.step(2)
    assert rig.hold_reason() == "disabled"
    rid = rig.answer()
    rig.step(5)
    rig.ctl.set_enabled(True)
    assert_executes(rig, rid)


def test_a_long_disable_replaces_the_plan_that_arrived_before_it() -> None:
    # the plan's observation is older than keep_plan_s once enabled again: a new plan is asked for and executed
    rig = Rig()
    rig.answer_all_until_moving()
    rig.step_until(lambda t: t[0] == "waiting_plan", timeout_ticks=30)
    rig.ctl.set_enabled(False)
    rig.step(2)
    old = rig.answer()
    rig.step(60)  # 2 s > keep_plan_s
    rig.ctl.set_enabled(True)
    rig.step()
    assert rig.requests[-1] > old and rig.ticks[-1][0] == "waiting_plan"
    rid = rig.answer()
    assert_executes(rig, rid)


def test_the_plan_that_ends_an_expert_error_is_executed() -> None:
    # the expert fails: hold, the plan dropped, a new one asked for; its answer ends the hold and is executed
    rig = Rig()
    rig.answer_all_until_moving()
    rig.step_until(lambda t: t[0] == "waiting_plan", timeout_ticks=30)
    rig.expert_fails = True
    rid = rig.answer()
    rig.step()
    assert rig.hold_reason() == "expert_error"
    assert rig.requests[-1] > rid  # asked again after the failure
    rig.step(5)
    rig.expert_fails = False
    rid = rig.answer()
    assert_executes(rig, rid)


def test_the_plan_that_ends_a_nan_action_hold_is_executed() -> None:
    rig = Rig()
    rig.answer_all_until_moving()
    rig.step_until(lambda t: t[0] == "waiting_plan", timeout_ticks=30)
    rig.expert.nan = True
    n_commands = len(rig.commands)
    rig.answer()
    rig.step()
    assert rig.hold_reason() == "nan_action"
    rig.step(5)
    assert all(np.all(np.isfinite(c)) for c in rig.commands[n_commands:])
    rig.expert.nan = False
    rid = rig.answer()
    assert_executes(rig, rid)


def test_a_late_answer_to_a_repeated_request_does_not_interrupt_the_plan_that_ended_the_hold() -> None:
    # the planner timed out and was asked again and again; it answers the second-newest request: that plan runs
    # all its segments (overlap mode, 3 x 6 ticks = 0.6 s > the timeout), the newest request (the same question
    # once more) does not time out under it mid-plan
    rig = Rig("overlap", planner_timeout_s=0.5)
    rig.answer_all_until_moving()
    rig.step_until(lambda t: t[2] == "planner_timeout", timeout_ticks=60)
    rig.step_until(lambda t: len(rig.requests) >= 4 and t[3] is not None, timeout_ticks=60)
    rid = rig.answer(rig.requests[-2])
    assert_executes(rig, rid)
    rig.step(12)
    assert "holding" not in rig.phases()[-18:], rig.ticks[-18:]
    assert {t[1] for t in rig.ticks[-18:] if t[0] == "moving"} == {rid}
