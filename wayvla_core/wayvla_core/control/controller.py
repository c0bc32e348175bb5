"""The executor's segment state machine (no ROS): plans in, one smoothed joint command per tick out.

Execution semantics (paper §4.1, docs/architecture.md "Execution semantics"):
- each waypoint i is a segment: the expert runs from the measured state s_i, the first d_i of its
  D actions are streamed one per tick through the ruckig smoother;
- receding horizon: a new plan is requested as soon as the first segment of the current plan has been
  executed. `wait` holds the arms until it arrives (the paper's robot protocol); `overlap` goes on with
  the current plan's next segments and switches to the new plan at the next segment boundary; `plan`
  executes every segment of a plan and requests the next one when it is used up (the in-process evaluation's
  protocol, `wayvla-eval --replan plan`: the arms hold while the planner works, once per plan);
- an ended (d = 0) plan whose waypoints are used up, or an empty plan, leads to a new request;
- look-ahead (optional): the next segment's expert starts `lookahead_ticks` before the current segment
  ends, from the state the current segment is commanded to reach (its last action) plus the robot's present
  offset from its command (measured - commanded: a gripper holding an object stays open by it); adaptive (the default),
  it starts earlier when the expert's recent wall latencies say it needs longer (a slower or busier machine),
  never before the segment's own first tick;
- safety: stale joint states, a disabled executor, a silent planner, NaN actions or a failed expert make
  it hold (ruckig braking to zero velocity) and it recovers when the inputs return; a measured state far
  from the command (the robot is blocked, or was moved by a reset) makes it bring the command to the
  robot within the limits and replan from there. No command ever steps beyond the velocity limit.
- a plan arrived: one path whatever the phase. `on_plan` validates it and, if it answers an open request,
  keeps it as the incoming plan; the tick takes the incoming plan at the first moment nothing is executing
  (a segment boundary, waiting, or the tick that ends a hold). A hold never throws it away: the plan that ends
  a hold (the answer to the request repeated after a planner timeout, or to the one sent after a NaN or a
  failed expert, or one that arrived while the joint states were stale, the sim stopped or the executor
  disabled) is the plan executed next. Only plans whose observation is no longer true are dropped: those asked
  for before a tracking error (the robot is elsewhere), and those asked for before a hold longer than
  `keep_plan_s` (tests/core/control/test_holds.py).

The caller (the ROS node, or a test) drives it: `on_joint_state`, `on_plan`, `set_enabled`, and `tick`
once per control period; the expert runs behind `submit`, a function returning a Future.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wayvla_core.control.smoothing import Smoother
from wayvla_core.control.validation import PlanLimits, PlanRejected, validate_plan
from wayvla_core.profiles import Limits
from wayvla_core.types import Plan, Waypoint

MOVING, WAITING_PLAN, WAITING_EXPERT, HOLDING, IDLE = "moving", "waiting_plan", "waiting_expert", "holding", "idle"
REPLAN_MODES = ("wait", "overlap", "plan")
# Holds after which the current plan is resumed (if short) rather than replaced by a new one.
PAUSE_REASONS = ("stale_joint_states", "stopped_sim")


@dataclass
class ControllerConfig:
    dt: float = 1.0 / 30.0
    replan_mode: str = "wait"
    lookahead_ticks: int = 0  # 0 = off
    lookahead_adaptive: bool = True  # start earlier than lookahead_ticks when the expert has lately taken longer
    smoother_lead_ticks: int = 3  # ruckig is steered to the action this many ticks ahead, to arrive there at rest
    stale_joint_state_s: float = 0.1
    planner_timeout_s: float = 5.0
    resync_threshold: float = 0.3  # rad (or m): measured state this far from the command = robot moved elsewhere
    min_request_interval_s: float = 0.1  # an empty answer is not re-asked faster than this
    keep_plan_s: float = 1.0  # after a joint-state gap up to this long the plan is resumed, else replaced

    def __post_init__(self) -> None:
        if self.replan_mode not in REPLAN_MODES:
            raise ValueError(f"replan_mode {self.replan_mode!r} is unknown; use one of {REPLAN_MODES}")
        if self.lookahead_ticks < 0:
            raise ValueError(f"lookahead_ticks must be >= 0, got {self.lookahead_ticks}")
        if not 0 <= self.smoother_lead_ticks <= 16:
            raise ValueError(f"smoother_lead_ticks must be in 0..16, got {self.smoother_lead_ticks}")


@dataclass
class ExpertJob:
    """One expert call: waypoint `index` of plan `request_id`, from `state`."""

    request_id: int
    index: int
    state: np.ndarray
    waypoint: Waypoint
    lookahead: bool
    plan: Plan
    submitted_s: float = 0.0
    # (action_dim,) the command in force when the segment starts (None before the first): its gripper part is
    # the commanded gripper state the policy reads (a gripper closed on an object measures wider than closed)
    command: np.ndarray | None = None


@dataclass
class ExpertResult:
    actions: np.ndarray  # (D, action_dim) robot units
    latency_ms: float  # prefix + denoising (+ injected delay), ms


@dataclass
class Status:
    phase: str = IDLE
    hold_reason: str = ""
    request_id: int = 0
    waypoint_index: int = 0
    segment_tick: int = 0
    expert_latency_ms: float = 0.0
    lookahead: bool = False
    plans_rejected: int = 0
    holds: int = 0
    commands_sent: int = 0


@dataclass
class TickOutput:
    command: np.ndarray | None  # (action_dim,) to publish, or None (nothing safe to send yet)
    request_id: int | None  # a PlanRequest to send now
    status: Status
    log: list[str] = field(default_factory=list)  # events worth a log line


@dataclass
class _Segment:
    request_id: int
    index: int
    actions: np.ndarray  # (d, action_dim): streamed one per tick
    latency_ms: float
    lookahead: bool
    tick: int = 0
    horizon: np.ndarray | None = None  # (D, action_dim): all the expert's actions, for the smoother's lead target
    launched_next: bool = False  # the look-ahead for the next segment was tried


class Controller:
    def __init__(self, config: ControllerConfig, limits: Limits, plan_limits: PlanLimits,
                 submit: Callable[[ExpertJob], Future], clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = config
        self.limits = limits
        self.plan_limits = plan_limits
        self.submit = submit
        self.clock = clock
        self.smoother = Smoother(limits, config.dt)
        self.status = Status()
        self.enabled = True
        # inputs
        self.measured: np.ndarray | None = None
        self.measured_recv_s = -np.inf
        self.measured_stamp: float | None = None
        self.stamp_changed_s = -np.inf
        # plans and requests
        self.next_request_id = 1
        self.sent_ids: dict[int, float] = {}  # outstanding request id -> time sent
        self.last_request_s = -np.inf
        self.plan: Plan | None = None
        self.plan_id = 0
        self.wp_index = 0
        self.incoming: tuple[int, Plan] | None = None  # accepted, not started (overlap: waits for a boundary)
        self.incoming_asked_s = -np.inf  # when the incoming plan's request was sent (its observation's age)
        self.requested_after_first = False  # the receding-horizon request for the current plan went out
        # expert and segment
        self.job: ExpertJob | None = None
        self.future: Future | None = None
        self.segment: _Segment | None = None
        self.fault = ""  # nan_action / expert_error / planner_timeout: cleared by the next accepted plan
        self.holding = False
        self.hold_since = -np.inf
        self.tracking = False  # the measured state is far from the command: converging before replanning
        self.last_command: np.ndarray | None = None
        self.unsafe_commands = 0
        self.expert_wall_s: deque[float] = deque(maxlen=4)  # submit -> result of the last expert calls
        self._log: list[str] = []

    # ------------------------------------------------------------------ inputs
    def on_joint_state(self, position: np.ndarray, stamp_s: float | None = None) -> None:
        now = self.clock()
        p = np.asarray(position, dtype=np.float64)
        if p.shape != (len(self.limits.velocity),) or not np.all(np.isfinite(p)):
            return  # a partial or non-finite state is not a measurement; staleness will show it
        self.measured, self.measured_recv_s = p, now
        if stamp_s is None or stamp_s != self.measured_stamp:
            self.stamp_changed_s = now
        self.measured_stamp = stamp_s

    def on_plan(self, msg: Any, request_id: int) -> str | None:
        """Validate and (if it answers one of our requests) accept a plan; returns the rejection reason."""
        try:
            plan = validate_plan(msg, self.plan_limits)
        except PlanRejected as e:
            self.status.plans_rejected += 1
            return str(e)
        if request_id not in self.sent_ids or request_id <= max(self.plan_id, self.incoming[0] if self.incoming else 0):
            return None  # not ours, or older than what we have: ignored, not an error
        asked = self.sent_ids[request_id]
        if self.fault == "planner_timeout":
            self.sent_ids.clear()  # the other open requests repeat the question this plan answers
        for rid in [r for r in self.sent_ids if r <= request_id]:
            del self.sent_ids[rid]
        self.incoming, self.incoming_asked_s = (request_id, plan), asked
        if self.fault in ("planner_timeout", "nan_action", "expert_error"):
            self._log.append(f"recovered from {self.fault}: plan {request_id} arrived")
            self.fault = ""
        return None

    def set_enabled(self, enabled: bool) -> None:
        self.enabled = bool(enabled)

    # ------------------------------------------------------------------ the tick
    def tick(self) -> TickOutput:
        now = self.clock()
        st = self.status
        request: int | None = None
        if self.measured is None:
            st.phase = IDLE
            return self._out(None, None)
        if not self.smoother.ready:
            self.smoother.reset(self.measured)
        reason = self._hold_reason(now)
        if not reason and self._far_from_command():
            # The robot is not where it was commanded (blocked, or moved by a reset): stop executing and
            # bring the command to it within the limits, then replan from there.
            self.tracking = True
            reason = "tracking_error"
            self._log.append("measured state far from the command: holding, then replanning from the measured state")
        if reason:
            self._hold(reason, now)
            if reason == "planner_timeout" and now - self.last_request_s > self.cfg.planner_timeout_s:
                request = self._request(now)  # keep asking: a restarted planner answers the newest
            st.phase, st.hold_reason = HOLDING, reason
            st.segment_tick = 0
            if reason == "tracking_error":
                command = self.smoother.step(self.measured)
                if np.max(np.abs(self.measured - self.smoother.state.position)) < 0.2 * self.cfg.resync_threshold:
                    self.tracking = False
                return self._out(command, request)
            return self._out(self.smoother.hold(), request)
        if self.holding:  # inputs are back
            request = self._leave_hold(now)
        elif self.plan is None and self.incoming is None and not self.sent_ids:
            request = self._request(now)  # start-up: first request

        self._maybe_switch_plan()
        if self.segment is None:
            self._start_segment_if_ready(now)
            if self.fault:  # the expert returned NaN or failed: hold from this tick
                return self.tick_fault(request)
        if self.segment is None:
            if self.plan is not None and self.wp_index >= len(self.plan.waypoints) and not self.sent_ids \
                    and self.incoming is None and request is None \
                    and now - self.last_request_s >= self.cfg.min_request_interval_s:
                request = self._request(now)  # used-up or empty plan: ask again
            st.phase = WAITING_EXPERT if self.future is not None else WAITING_PLAN
            st.segment_tick = 0
            return self._out(self.smoother.hold(), request)

        seg = self.segment
        # The smoother goes for the expert's action a few ticks ahead, to arrive there at rest (ruckig's position
        # interface, zero target velocity): it follows the stream closely, filters the expert's tick-to-tick
        # noise and never overshoots it. Aiming at the current action with the stream's velocity instead looks
        # one tick ahead only: a target too close for that velocity makes ruckig back up first, and the
        # commands moved the wrong way and lagged the stream by ~0.15 rad (tests/core/control/test_smoothing.py).
        ahead = seg.horizon if seg.horizon is not None else seg.actions
        command = self.smoother.step(ahead[min(seg.tick + self.cfg.smoother_lead_ticks, len(ahead) - 1)])
        seg.tick += 1
        st.phase, st.request_id, st.waypoint_index = MOVING, seg.request_id, seg.index
        st.segment_tick, st.expert_latency_ms, st.lookahead = seg.tick, seg.latency_ms, seg.lookahead
        left = len(seg.actions) - seg.tick
        if self.cfg.lookahead_ticks and not seg.launched_next and left <= self.lookahead_lead() \
                and self.future is None:
            seg.launched_next = True
            self._launch_next(now, seg, lookahead=True)
        if left == 0:
            r = self._end_segment(now)
            request = r if r is not None else request
        return self._out(command, request)

    def lookahead_lead(self) -> int:
        """Ticks before a segment's end at which the next segment's expert starts: `lookahead_ticks`, or (adaptive)
        enough for the slowest of the last expert calls, submit to result, plus one tick."""
        lead = self.cfg.lookahead_ticks
        if self.cfg.lookahead_adaptive and self.expert_wall_s:
            lead = max(lead, math.ceil(max(self.expert_wall_s) / self.cfg.dt) + 1)
        return lead

    def tick_fault(self, request: int | None) -> TickOutput:
        st = self.status
        self._hold(self.fault, self.clock())
        st.phase, st.hold_reason, st.segment_tick = HOLDING, self.fault, 0
        if not self.sent_ids:
            request = self._request(self.clock())
        return self._out(self.smoother.hold(), request)

    # ------------------------------------------------------------------ internals
    def _hold_reason(self, now: float) -> str:
        if not self.enabled:
            return "disabled"
        stale = self.cfg.stale_joint_state_s
        if now - self.measured_recv_s > stale:
            return "stale_joint_states"
        if now - self.stamp_changed_s > stale:
            return "stopped_sim"  # messages arrive but their time does not advance
        if self.tracking:
            return "tracking_error"
        if self.fault:
            return self.fault
        if self.sent_ids and now - max(self.sent_ids.values()) > self.cfg.planner_timeout_s:
            self.fault = "planner_timeout"
            return self.fault
        return ""

    def _far_from_command(self) -> bool:
        s = self.smoother.state
        return s is not None and bool(np.max(np.abs(self.measured - s.position)) > self.cfg.resync_threshold)

    def _request(self, now: float) -> int:
        rid = self.next_request_id
        self.next_request_id += 1
        self.sent_ids[rid] = now
        self.last_request_s = now
        return rid

    def _hold(self, reason: str, now: float) -> None:
        """Hold (or go on holding) for `reason`. A gap in the inputs (PAUSE_REASONS) keeps the plan and restarts
        its segment; any other reason drops the plan. The open requests and an incoming plan stay (the one that
        arrives or is answered during the hold is executed after it), except after a tracking error: the robot is
        not where they were planned from."""
        if not self.holding:
            self.holding = True
            self.status.holds += 1
            self._log.append(f"holding: {reason}")
            self.hold_since = now
        if reason in PAUSE_REASONS:
            self._pause_execution()  # a short gap in the inputs: the plan stays, the segment restarts
        else:
            self._drop_plan()
            if reason == "tracking_error":
                self._forget_requests()

    def _leave_hold(self, now: float) -> int | None:
        """The inputs are back: go on with the plan that arrived during the hold, or the paused plan (a short gap),
        or the open request; ask for a new plan only when there is none. Returns a request to send, if any."""
        self.holding = False
        was, self.status.hold_reason = self.status.hold_reason, ""
        short = now - self.hold_since <= self.cfg.keep_plan_s
        if not short:
            self._forget_requests(before=self.hold_since)  # planned from observations older than keep_plan_s
        if not (was in PAUSE_REASONS and short):
            self._drop_plan()
        if self.incoming is not None:
            self._log.append(f"resuming with plan {self.incoming[0]}, which arrived during the hold")
        elif self.plan is not None:
            self._log.append(f"resuming plan {self.plan_id} at waypoint {self.wp_index} from the measured state")
        elif self.sent_ids:
            self._log.append(f"resuming: waiting for the answer to request {max(self.sent_ids)}")
        else:
            self._log.append("resuming with a new plan")
            return self._request(now)
        return None

    def _forget_requests(self, before: float = np.inf) -> None:
        """Forget the open requests sent before `before`, and the incoming plan if its request was (a late answer
        to them is ignored)."""
        if self.incoming is not None and self.incoming_asked_s < before:
            self.incoming = None
        for rid in [r for r, t in self.sent_ids.items() if t < before]:
            del self.sent_ids[rid]

    def _pause_execution(self) -> None:
        """Stop the segment and any expert work (their start state is no longer true); keep the plan."""
        if self.segment is not None:
            self.wp_index = self.segment.index  # the interrupted waypoint runs again, from the measured state
        self.segment, self.job, self.future = None, None, None

    def _maybe_switch_plan(self) -> None:
        """Take the incoming plan now if nothing is being executed (a boundary, or waiting)."""
        if self.incoming is None or self.segment is not None:
            return
        if self.job is not None and self.job.request_id != self.incoming[0] and self.cfg.replan_mode == "overlap" \
                and self.plan is not None and self.job.request_id == self.plan_id:
            return  # overlap: a look-ahead segment of the current plan is ready or running; switch after it
        self._take_incoming()

    def _take_incoming(self) -> None:
        rid, plan = self.incoming
        self.incoming = None
        self.plan, self.plan_id, self.wp_index = plan, rid, 0
        self.requested_after_first = False
        if self.job is not None and self.job.request_id != rid:
            self.job, self.future = None, None  # expert work for the old plan is not needed
        self._log.append(f"plan {rid}: {len(plan.waypoints)} waypoints, ends={plan.ends}")

    def _launch_next(self, now: float, seg: _Segment, lookahead: bool) -> None:
        """Submit the expert for the segment after `seg`: the incoming plan's first, else (overlap, plan) the next."""
        if self.incoming is not None:
            rid, plan, index = self.incoming[0], self.incoming[1], 0
        elif self.cfg.replan_mode in ("overlap", "plan") and self.plan is not None and seg.request_id == self.plan_id:
            rid, plan, index = self.plan_id, self.plan, seg.index + 1
        else:
            return  # wait mode: the next segment belongs to a plan that has not arrived
        if index >= len(plan.waypoints):
            return
        # The segment has not ended yet: its start state is the one it is commanded to reach, offset by what the
        # robot does not follow of its command now. The expert learned from measured states: a gripper closed on
        # an object measures the object's width, and a commanded "closed" state put it off its data on every
        # look-ahead segment of a carry (pepper_swap's places missed in make demo, not in wayvla-eval)
        end = seg.actions[-1].copy()
        start = end if self.measured is None or self.last_command is None else end + self.measured - self.last_command
        self._submit(ExpertJob(rid, index, start, plan.waypoints[index], lookahead, plan, command=end.copy()), now)

    def _command_in_force(self) -> np.ndarray | None:
        return None if self.last_command is None else self.last_command.copy()

    def _submit(self, job: ExpertJob, now: float) -> None:
        job.submitted_s = now
        self.job, self.future = job, self.submit(job)
        self.future.add_done_callback(lambda f: self._expert_done(job, f))

    def _expert_done(self, job: ExpertJob, fut: Future) -> None:
        """Record the call's wall latency, submit to result, for the look-ahead (on the thread that ended `fut`)."""
        if fut.exception() is None:
            self.expert_wall_s.append(self.clock() - job.submitted_s)

    def _start_segment_if_ready(self, now: float) -> None:
        if self.plan is None or self.wp_index >= len(self.plan.waypoints):
            return
        if self.job is not None and (self.job.request_id, self.job.index) != (self.plan_id, self.wp_index):
            self.job, self.future = None, None
        if self.job is None:
            wp = self.plan.waypoints[self.wp_index]
            self._submit(ExpertJob(self.plan_id, self.wp_index, self.measured.copy(), wp, False, self.plan,
                                   command=self._command_in_force()), now)
        if not self.future.done():
            return
        job, fut = self.job, self.future
        self.job, self.future = None, None
        try:
            res: ExpertResult = fut.result()
        except Exception as e:  # noqa: BLE001 - any expert failure makes the executor hold, never crash
            self.fault = "expert_error"
            self._log.append(f"expert failed on waypoint {job.index} of plan {job.request_id}: {e!r}")
            self._drop_plan()
            return
        d = job.waypoint.duration
        acts = np.asarray(res.actions, dtype=np.float64)
        if acts.ndim != 2 or acts.shape[0] < d or acts.shape[1] != len(self.limits.velocity) \
                or not np.all(np.isfinite(acts[:d])):
            self.fault = "nan_action"
            self._log.append(f"expert gave unusable actions {acts.shape} (non-finite or short) on waypoint "
                             f"{job.index} of plan {job.request_id}; not sent")
            self._drop_plan()
            return
        self.segment = _Segment(job.request_id, job.index, acts[:d].copy(), float(res.latency_ms), job.lookahead,
                                horizon=acts.copy() if np.all(np.isfinite(acts)) else acts[:d].copy())

    def _drop_plan(self) -> None:
        """Forget the plan, the segment and any expert work (their start state is no longer true)."""
        self.plan, self.segment, self.job, self.future = None, None, None, None
        self.wp_index = 0

    def _end_segment(self, now: float) -> int | None:
        seg = self.segment
        self.segment = None
        request = None
        first = seg.index == 0 and seg.request_id == self.plan_id
        if first and not self.requested_after_first and self.cfg.replan_mode != "plan":
            self.requested_after_first = True
            if self.incoming is None and not self.sent_ids:
                request = self._request(now)  # receding horizon: the first segment is done
        self.wp_index = seg.index + 1
        if self.cfg.replan_mode == "wait" and self.incoming is None and self.plan is not None:
            self.wp_index = len(self.plan.waypoints)  # wait: the rest of this plan is not executed
        if self.plan is not None and self.wp_index >= len(self.plan.waypoints) and request is None \
                and not self.sent_ids and self.incoming is None:
            request = self._request(now)  # used up (or ended) with nothing asked yet
        # Without look-ahead the next expert starts now, from the measured state.
        if self.future is None:
            self._maybe_switch_plan()
            if self.plan is not None and self.wp_index < len(self.plan.waypoints):
                wp = self.plan.waypoints[self.wp_index]
                self._submit(ExpertJob(self.plan_id, self.wp_index, self.measured.copy(), wp, False, self.plan,
                                       command=self._command_in_force()), now)
        return request

    def _out(self, command: np.ndarray | None, request: int | None) -> TickOutput:
        if command is not None and not self._safe(command):
            self.unsafe_commands += 1
            self._log.append(f"refused an unsafe command {command!r}; repeating the last safe one")
            command = self.last_command
        if command is not None:
            self.last_command = command
            self.status.commands_sent += 1
        log, self._log = self._log, []
        return TickOutput(command, request, self.status, log)

    def _safe(self, command: np.ndarray) -> bool:
        lim = self.limits
        if command.shape != lim.velocity.shape or not np.all(np.isfinite(command)):
            return False
        if np.any(command < lim.position_lo - 1e-9) or np.any(command > lim.position_hi + 1e-9):
            return False
        if self.last_command is not None:
            step = np.abs(command - self.last_command)
            if np.any(step > lim.velocity * self.cfg.dt * 1.01 + 1e-9):
                return False
        return True
