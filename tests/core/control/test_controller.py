"""The executor's segment state machine on a simulated clock: replanning protocol, look-ahead, holds."""

from __future__ import annotations

import re

import numpy as np

from tests.support.fakes import HOME, LIMITS, PROFILE, FakeClock, FakeExpert, ramp_plan
from wayvla_core.control.controller import Controller, ControllerConfig
from wayvla_core.control.validation import PlanLimits

DT = 1 / 30
PLAN_LIMITS = PlanLimits(PROFILE.config_names, PROFILE.gripper_names, LIMITS.position_lo[:14],
                         LIMITS.position_hi[:14])


class Rig:
    """Controller + fake expert + a robot that tracks the command exactly + a planner answering after `plan_ticks`."""

    def __init__(self, mode: str = "wait", expert_ticks: int = 0, plan_ticks: int = 2, lookahead: int = 0,
                 nan: bool = False, k: int = 3, d: int = 6, **cfg) -> None:
        self.clock = FakeClock()
        self.expert = FakeExpert(expert_ticks, nan=nan)
        self.ctl = Controller(ControllerConfig(dt=DT, replan_mode=mode, lookahead_ticks=lookahead, **cfg), LIMITS,
                              PLAN_LIMITS, self.expert.submit, clock=self.clock)
        self.q = HOME.copy()
        self.plan_ticks, self.k, self.d = plan_ticks, k, d
        self.inbox: list[tuple[int, int]] = []  # (ticks left, request id)
        self.requests: list[int] = []
        self.phases: list[str] = []
        self.commands: list[np.ndarray] = []
        self.planner_alive = True
        self.publish_joint_states = True
        self.statuses = []

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.clock.t += DT
            if self.publish_joint_states:
                self.ctl.on_joint_state(self.q, stamp_s=self.clock.t)
            for item in list(self.inbox):
                if item[0] <= 0:
                    self.inbox.remove(item)
                    if self.planner_alive:
                        self.ctl.on_plan(ramp_plan(self.q, k=self.k, d=self.d), item[1])
                else:
                    self.inbox[self.inbox.index(item)] = (item[0] - 1, item[1])
            self.expert.advance()
            out = self.ctl.tick()
            if out.request_id is not None:
                self.requests.append(out.request_id)
                self.inbox.append((self.plan_ticks, out.request_id))
            if out.command is not None:
                self.commands.append(out.command)
                self.q = out.command.copy()
            self.phases.append(out.status.phase)
            self.statuses.append((out.status.phase, out.status.request_id, out.status.waypoint_index,
                                  out.status.hold_reason))

    def phase_string(self) -> str:
        code = {"moving": "M", "waiting_plan": "P", "waiting_expert": "E", "holding": "H", "idle": "I"}
        return "".join(code[p] for p in self.phases)


def check_limits(commands: list[np.ndarray]) -> None:
    c = np.asarray(commands)
    assert np.all(np.isfinite(c))
    assert np.all(c >= LIMITS.position_lo - 1e-9) and np.all(c <= LIMITS.position_hi + 1e-9)
    v = np.abs(np.diff(c, axis=0)) / DT
    assert np.all(v <= LIMITS.velocity * 1.01 + 1e-9)


def test_wait_mode_runs_only_the_first_segment_and_holds_until_the_next_plan() -> None:
    rig = Rig("wait", expert_ticks=3, plan_ticks=4, d=6)
    rig.step(120)
    s = rig.phase_string()
    # start: a request, the plan, the expert, then per plan: d moving ticks, wait for the plan, wait for the expert
    assert re.fullmatch(r"P+E+(M{6}P+E+)+M*P*E*", s), s
    assert len(rig.requests) >= 5 and rig.requests == sorted(rig.requests)
    # every executed segment is waypoint 0 of its plan, and each plan runs exactly one segment
    moving = [(rid, wi) for ph, rid, wi, _ in rig.statuses if ph == "moving"]
    assert {wi for _, wi in moving} == {0}
    assert len({rid for rid, _ in moving}) >= 5
    check_limits(rig.commands)


def test_overlap_mode_keeps_moving_on_the_current_plan_and_switches_at_a_boundary() -> None:
    rig = Rig("overlap", expert_ticks=0, plan_ticks=8, d=6, k=3)
    rig.step(150)
    moving = [(rid, wi) for ph, rid, wi, _ in rig.statuses if ph == "moving"]
    # the request goes out after segment 0; segments 1.. of the same plan run while the planner works
    assert any(wi == 1 for _, wi in moving), moving
    # a plan switch happens at a segment boundary: the first tick of every new plan id is waypoint 0
    seen = set()
    for rid, wi in moving:
        if rid not in seen:
            seen.add(rid)
            assert wi == 0
    # with a fast expert and plan latency < remaining segments, there is no waiting after start-up
    s = rig.phase_string()
    first_move = s.index("M")
    assert "P" not in s[first_move:], s
    check_limits(rig.commands)


def test_plan_mode_runs_every_segment_of_a_plan_then_requests_the_next() -> None:
    rig = Rig("plan", expert_ticks=3, plan_ticks=4, lookahead=4, d=6, k=3)
    rig.step(150)
    moving = [(rid, wi) for ph, rid, wi, _ in rig.statuses if ph == "moving"]
    plans = sorted({rid for rid, _ in moving})
    assert len(plans) >= 3 and rig.requests == sorted(rig.requests)
    # each finished plan ran all its 3 segments, 6 ticks each, in order; one request per plan
    for rid in plans[:-1]:
        assert [wi for r, wi in moving if r == rid] == [0] * 6 + [1] * 6 + [2] * 6, rid
    assert len(rig.requests) == len(plans) or len(rig.requests) == len(plans) + 1
    # the arms wait for the planner once per plan (after its last segment), not after its first; the look-ahead
    # hides the expert between segments
    s = rig.phase_string()
    assert re.fullmatch(r"P+E*(M{18}P+E*)+M*P*E*", s), s
    check_limits(rig.commands)


def test_lookahead_hides_the_expert_latency_in_overlap_mode() -> None:
    rig_no = Rig("overlap", expert_ticks=4, plan_ticks=6, d=8)
    rig_la = Rig("overlap", expert_ticks=4, plan_ticks=6, d=8, lookahead=6)
    for rig in (rig_no, rig_la):
        rig.step(240)
    duty_no = rig_no.phases[60:].count("moving") / 180
    duty_la = rig_la.phases[60:].count("moving") / 180
    assert duty_la > 0.97 > duty_no + 0.1, (duty_no, duty_la)
    assert any(j.lookahead for j in rig_la.expert.jobs)
    # a look-ahead expert starts from the state the running segment is commanded to reach
    assert all(not j.lookahead for j in rig_no.expert.jobs)
    check_limits(rig_la.commands)


def test_adaptive_lookahead_starts_a_slow_expert_early_enough() -> None:
    """An expert slower than the fixed look-ahead (a busier machine): the fixed one waits at every boundary, the
    adaptive one learns the expert's wall latency and starts early enough to hide it."""
    fixed = Rig("plan", expert_ticks=10, plan_ticks=2, lookahead=3, d=16, k=4, lookahead_adaptive=False)
    adaptive = Rig("plan", expert_ticks=10, plan_ticks=2, lookahead=3, d=16, k=4)
    for rig in (fixed, adaptive):
        rig.step(400)
    # within a plan (segments 1..3), the expert waits; the plan boundary (segment 0) waits for planner + expert
    waits = {}
    for name, rig in (("fixed", fixed), ("adaptive", adaptive)):
        s = rig.phase_string()[100:]
        waits[name] = len(re.findall(r"ME+M", s))  # an expert wait between two moving segments of one plan
    assert waits["fixed"] >= 6 and waits["adaptive"] == 0, waits
    assert adaptive.ctl.lookahead_lead() == 12 and fixed.ctl.lookahead_lead() == 3  # 11 ticks submit -> result, + 1
    assert all(np.allclose(j.state, j.command) for j in adaptive.expert.jobs if j.lookahead)
    check_limits(adaptive.commands)


def test_a_lookahead_expert_starts_off_its_command_by_the_robots_offset() -> None:
    """The look-ahead start carries the robot's present offset from its command: a gripper closed on an object
    measures wider than commanded, and the expert learned from measured states (a commanded one put it off its
    data on every look-ahead segment of a carry)."""
    rig = Rig("plan", expert_ticks=3, plan_ticks=4, lookahead=4, d=6, k=3)
    offset = np.zeros_like(HOME)
    offset[14:] = -0.03  # both grippers measure 3 cm off their command
    for _ in range(120):
        rig.step()
        if rig.commands:
            rig.q = rig.commands[-1] + offset
    jobs = [j for j in rig.expert.jobs if j.lookahead]
    assert len(jobs) >= 4
    for j in jobs:
        assert np.allclose(j.state[:14], j.command[:14]) and np.allclose(j.state[14:], j.command[14:] - 0.03)
    check_limits(rig.commands)


def test_segments_start_from_the_measured_state() -> None:
    rig = Rig("wait", expert_ticks=1, plan_ticks=2, d=5)
    rig.step(10)
    rig.q = rig.q + 0.01  # the robot is not exactly where commanded
    rig.step(40)
    later = [j for j in rig.expert.jobs if not j.lookahead][-1]
    assert np.allclose(later.state[:14], rig.ctl.measured[:14], atol=0.2)
    assert not np.allclose(later.state, HOME)


def test_stale_joint_states_hold_smoothly_and_recover() -> None:
    rig = Rig("overlap", expert_ticks=0, plan_ticks=3, d=10, k=5)
    rig.step(40)
    assert rig.phases[-1] == "moving"
    rig.publish_joint_states = False
    rig.step(3)  # 100 ms = 3 ticks: the hold starts on the tick after the state is older than that
    rig.step(1)
    assert rig.phases[-1] == "holding" and rig.statuses[-1][3] == "stale_joint_states"
    rig.step(30)
    c = np.asarray(rig.commands[-20:])
    assert np.allclose(c, c[-1])  # stopped
    check_limits(rig.commands)
    n_req = len(rig.requests)
    rig.publish_joint_states = True
    rig.step(30)
    assert "moving" in rig.phases[-20:] and len(rig.requests) > n_req  # after > 1 s: a new plan
    assert rig.ctl.status.holds == 1


def test_a_short_joint_state_gap_resumes_the_same_plan_from_the_measured_state() -> None:
    rig = Rig("overlap", expert_ticks=0, plan_ticks=20, d=10, k=5)
    rig.step(25)  # plan 1, waypoint 1 in progress; plan 2 requested
    plan_id, wp = rig.statuses[-1][1], rig.statuses[-1][2]
    n_req = len(rig.requests)
    rig.publish_joint_states = False
    rig.step(6)
    assert rig.statuses[-1][3] == "stale_joint_states"
    rig.publish_joint_states = True
    rig.step(3)
    moving = [(rid, wi) for ph, rid, wi, _ in rig.statuses[-3:] if ph == "moving"]
    assert moving and moving[0] == (plan_id, wp)  # the interrupted waypoint runs again
    assert len(rig.requests) == n_req  # no extra request: the outstanding one is still answered
    job = rig.expert.jobs[-1]
    assert np.allclose(job.state, rig.ctl.measured, atol=0.05)


def test_nan_actions_are_never_sent_and_a_new_plan_is_requested() -> None:
    rig = Rig("wait", expert_ticks=0, nan=True, d=6)
    rig.step(40)
    assert "moving" not in rig.phases
    assert {h for *_, h in rig.statuses if h} == {"nan_action"}
    assert len(rig.requests) >= 3
    assert all(np.all(np.isfinite(c)) for c in rig.commands)
    assert np.allclose(np.asarray(rig.commands), HOME)


def test_silent_planner_holds_after_the_timeout_and_recovers_when_one_answers() -> None:
    rig = Rig("wait", expert_ticks=0, plan_ticks=2, d=6, planner_timeout_s=0.5)
    rig.step(30)
    rig.planner_alive = False
    rig.step(30)
    assert rig.statuses[-1][0] == "holding" and rig.statuses[-1][3] == "planner_timeout"
    n_req = len(rig.requests)
    rig.step(30)
    assert len(rig.requests) > n_req  # it keeps asking
    rig.planner_alive = True
    rig.step(30)
    assert "moving" in rig.phases[-20:]


def test_disable_holds_and_enable_resumes() -> None:
    rig = Rig("overlap", d=8)
    rig.step(30)
    rig.ctl.set_enabled(False)
    rig.step(30)
    assert rig.statuses[-1][3] == "disabled"
    c = np.asarray(rig.commands[-10:])
    assert np.allclose(c, c[-1])
    rig.ctl.set_enabled(True)
    rig.step(30)
    assert "moving" in rig.phases[-20:]
    check_limits(rig.commands)


def test_no_command_before_the_first_joint_state() -> None:
    rig = Rig("wait")
    rig.publish_joint_states = False
    rig.step(5)
    assert rig.phases == ["idle"] * 5 and rig.commands == [] and rig.requests == []


def test_a_large_jump_of_the_measured_state_brings_the_command_there_within_limits_then_replans() -> None:
    rig = Rig("overlap", d=8, k=5)
    rig.step(40)
    n_req = len(rig.requests)
    rig.q = HOME.copy()
    rig.q[:14] = 0.6  # e.g. a sim reset moved the robot
    robot = rig.q.copy()
    rig.step(2)
    assert rig.statuses[-1][3] == "tracking_error"
    for _ in range(60):
        rig.q = robot.copy()  # the robot stays where it is while the command comes to it
        rig.step(1)
        if rig.phases[-1] != "holding":
            break
    assert np.allclose(rig.commands[-1][:14], 0.6, atol=0.1)
    rig.step(30)
    assert "moving" in rig.phases[-20:] and len(rig.requests) > n_req
    check_limits(rig.commands)


def test_an_empty_plan_leads_to_a_new_request_at_a_bounded_rate() -> None:
    rig = Rig("overlap", k=0, plan_ticks=0)
    rig.step(60)  # 2 s
    assert "moving" not in rig.phases and set(rig.phases) == {"waiting_plan"}
    # asked again after every empty answer, but not faster than min_request_interval_s (0.1 s = 3 ticks)
    assert 10 <= len(rig.requests) <= 21, len(rig.requests)
