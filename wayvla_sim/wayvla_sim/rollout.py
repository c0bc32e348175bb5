"""One episode of a policy in simulation, synchronously in sim time: the runner that closed-loop evaluation
(``wayvla-eval``) and takeover demonstrations (``wayvla-sim-demos --takeover``) share.

The policy objects run in-process (``wayvla_core.policy.Planner`` / ``Executor``) behind the executor's own segment
state machine, ruckig smoother and plan validation (``wayvla_core.control``): every 30 Hz tick the measured joint
state goes into the controller, its command into the sim, and the sim steps one control period. The planner and the
expert run while the sim is paused, so their latency costs no sim time (the node-based path, with real latency, is
the bringup stack). ``replan="plan"`` decodes a new plan once the current plan has been executed (the paper's
protocol in simulation); ``"receding"`` executes only each plan's first segment (the robot protocol). Each segment
starts from the measured state; its first d_i actions are streamed one per tick. ``erase_endpoint`` sets
q̃_i := s_i for every segment (for U). ``planner="scripted"`` / ``executor="interpolate"`` are the oracle-plan and
interpolation ablations.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from wayvla_core.control.controller import Controller, ControllerConfig, ExpertJob, ExpertResult
from wayvla_core.control.validation import PlanLimits
from wayvla_core.metrics import erase_endpoint
from wayvla_core.robots import dual_ar5_5 as robot
from wayvla_core.types import PLANNER_COMPILE_MODES, VALUE_BINS, Observation, Plan

REPLAN = ("plan", "receding")
PLANNERS = ("policy", "scripted")  # the checkpoint's planner, or the oracle plan of the scripted expert
EXECUTORS = ("policy", "interpolate")  # the checkpoint's expert, or linear interpolation to the waypoint
RETRY_S = 1.0  # a rejected plan is asked for again after this much sim time (arms held meanwhile)
PREFIX_STATE_TOLERANCE = 1e-3  # as the co-located node: reuse the planner's prefix for the plan's first segment
PATH = "in-process policy objects + executor controller/smoother/validation, synchronous in sim time"

# --- one episode -------------------------------------------------------------------------------------------
@dataclass
class RolloutConfig:
    replan: str = "plan"
    erase_endpoint: bool = False
    step_budget: int | None = None  # None = the task's
    image_size: int = 224  # rendered camera size (the demonstrations' size); the policy resizes
    planner: str = "policy"  # PLANNERS
    executor: str = "policy"  # EXECUTORS
    denoise_steps: int | None = None  # the expert's Euler steps; None = the checkpoint's num_denoise_steps
    temperature: float = 0.0  # the planner's sampling temperature; 0 = greedy
    waypoint_pull: float = 0.0  # the expert's endpoint pulled this far to its waypoint (policy.pull_to_waypoint)
    expert_samples: int = 1  # flow samples averaged per expert call (Executor.samples)
    value_bins: str = "mode"  # the planner's greedy value bins: "mode" (argmax) or "median"
    compile: str = "eager"  # the planner's passes and the expert's step: "eager" or "onnx" (ONNX Runtime)

    def __post_init__(self) -> None:
        if self.replan not in REPLAN:
            raise ValueError(f"replan must be one of {REPLAN}, got {self.replan!r}")
        if self.planner not in PLANNERS:
            raise ValueError(f"planner must be one of {PLANNERS}, got {self.planner!r}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS}, got {self.executor!r}")
        if self.step_budget is not None and self.step_budget < 1:
            raise ValueError(f"step_budget must be >= 1, got {self.step_budget}")
        if self.denoise_steps is not None and self.denoise_steps < 1:
            raise ValueError(f"denoise_steps must be >= 1, got {self.denoise_steps}")
        if not 0.0 <= self.temperature <= 10.0:
            raise ValueError(f"temperature must be in [0, 10], got {self.temperature}")
        if not 0.0 <= self.waypoint_pull <= 1.0:
            raise ValueError(f"waypoint_pull must be in [0, 1], got {self.waypoint_pull}")
        if not 1 <= self.expert_samples <= 64:
            raise ValueError(f"expert_samples must be in 1..64, got {self.expert_samples}")
        if self.value_bins not in VALUE_BINS:
            raise ValueError(f"value_bins must be one of {VALUE_BINS}, got {self.value_bins!r}")
        if self.compile not in PLANNER_COMPILE_MODES:
            raise ValueError(f"compile must be one of {PLANNER_COMPILE_MODES}, got {self.compile!r}")


def interpolate_actions(state: np.ndarray, waypoint, horizon: int, profile) -> np.ndarray:
    """(horizon, action_dim): linear from the state's configuration to q_i over d_i steps, then held; the
    waypoint's gripper throughout (the expert's action format, robot units)."""
    n = profile.n_config
    q0 = np.asarray(state, dtype=np.float64)[:n]
    frac = np.minimum(1.0, np.arange(1, horizon + 1) / max(int(waypoint.duration), 1))[:, None]
    q = q0 + frac * (np.asarray(waypoint.q, dtype=np.float64) - q0)
    g = np.broadcast_to(profile.gripper_widths(waypoint.gripper_closed), (horizon, profile.n_gripper))
    return np.concatenate([q, g], axis=1)


def expert_commands(sim, task: str) -> np.ndarray:
    """The scripted expert's commands [T, action_dim] from the sim's current (just reset) state: a demo's."""
    from wayvla_sim.scripted import ScriptedExpert

    return np.asarray(list(ScriptedExpert(sim, task)), dtype=np.float64)


def command_waypoints(state: np.ndarray, cmds: np.ndarray, profile) -> list:
    """The waypoints of commands [T, action_dim] from ``state``, extracted as the training data's are
    (wayvla_core.data.windows: the trajectory is the start state, then the commands)."""
    from wayvla_core.waypoints import waypoints_from_episode

    n = profile.n_config
    traj = np.concatenate([np.asarray(state)[None, :n], cmds[:, :n]])
    closed = profile.gripper_closed(cmds[:, n:])
    return waypoints_from_episode(traj, np.concatenate([closed[:1], closed]), profile.eta, profile.max_duration)


def oracle_waypoints(sim, task: str, profile) -> list:
    """The waypoints of the scripted expert's trajectory from the sim's current (just reset) state: the plan a
    perfect planner would decode."""
    return command_waypoints(sim.joint_positions(), expert_commands(sim, task), profile)  # from the initial poses


def expert_objects(sim, task: str, profile) -> dict[str, str | None]:
    """Per arm, the scene object the scripted expert's plan from the sim's current (just reset) state grasps: the
    one nearest the arm's TCP where its gripper first closes (None: the arm grasps nothing, or no plan)."""
    from wayvla_sim.scripted import PlanError, ScriptedExpert, grasped_objects

    n = profile.n_config
    try:
        cmds = np.asarray(list(ScriptedExpert(sim, task)), dtype=np.float64)
    except PlanError:
        return dict.fromkeys(robot.ARM_SIDES)
    objs = {o: sim.data.body(o).xpos[:2].copy() for o in sim.task.scene_objects()}
    return grasped_objects(cmds[:, :n], profile.gripper_closed(cmds[:, n:]), objs)


class EpisodeRunner:
    """Runs episodes of one policy on one sim (a process holds one runner)."""

    def __init__(self, planner, executor, cfg: RolloutConfig, sim_cameras: tuple[str, ...] | None = None) -> None:
        from wayvla_sim.sim import DualArmSim

        self.planner, self.executor, self.cfg = planner, executor, cfg
        self.profile = planner.profile
        self.cameras = tuple(planner.model.cfg.cameras)
        # the sim renders the policy's cameras, or more (a recorder of takeover demos needs all of them)
        sim_cameras = self.cameras if sim_cameras is None else tuple(sim_cameras)
        if not set(self.cameras) <= set(sim_cameras):
            raise ValueError(f"sim_cameras {sim_cameras} lack the policy's cameras {self.cameras}")
        self.sim = DualArmSim(cfg.image_size, cameras=sim_cameras)
        self.limits = self.profile.limits()
        n = self.profile.n_config
        self.plan_limits = PlanLimits(self.profile.config_names, self.profile.gripper_names,
                                      self.limits.position_lo[:n], self.limits.position_hi[:n],
                                      self.profile.max_duration, self.profile.max_blocks)

    def _observation(self, state: np.ndarray, command: np.ndarray | None) -> Observation:
        """The cameras now, ``state``, and the gripper state of ``command`` (the one in force; None = measured)."""
        n = self.profile.n_config
        closed = None if command is None else self.profile.gripper_closed(np.asarray(command)[n:])
        return Observation({c: self.sim.render(c) for c in self.cameras}, state, self.instruction, self.sim.time,
                           gripper_closed=closed)

    def _submit(self, job: ExpertJob) -> Future:
        """The expert, synchronously: the returned future is already done (the controller starts the segment now)."""
        fut: Future = Future()
        t0 = time.perf_counter()
        try:
            wp = erase_endpoint(job.waypoint, job.state) if self.cfg.erase_endpoint else job.waypoint
            state, kw = job.state, {}
            pp = self._plan_prefix
            if job.index == 0 and not job.lookahead and pp is not None and pp[0] == job.request_id \
                    and np.max(np.abs(pp[1].state - job.state)) <= PREFIX_STATE_TOLERANCE:
                kw["prefix"], state = pp[1], pp[1].state
                self.counts["prefix_reused"] += 1
            if self.cfg.planner == "scripted" and job.request_id == self._oracle_rid:
                self._oracle_done = max(self._oracle_done, job.index + 1)  # the oracle goes on after it
            if self.cfg.executor == "interpolate":
                acts = interpolate_actions(job.state, wp, self.executor.horizon, self.profile)
            else:
                acts = self.executor.actions(self._observation(job.state, job.command), self.instruction, state, wp,
                                             **kw)
            if not np.all(np.isfinite(acts[: wp.duration])):
                self.counts["nan_actions"] += 1
            self.counts["segments"] += 1
            self.policy_s += time.perf_counter() - t0
            fut.set_result(ExpertResult(acts, 1000.0 * (time.perf_counter() - t0)))
        except Exception as e:  # noqa: BLE001 - the controller holds on a failed expert, as the node does
            self.counts["expert_errors"] += 1
            self.errors.append(f"expert: {e!r}")
            fut.set_exception(e)
        return fut

    def _deliver(self, ctl: Controller, rid: int) -> bool:
        """Decode a plan from the current observation and hand it to the controller; False if it was rejected."""
        t0 = time.perf_counter()
        if self.cfg.planner == "scripted":  # from the first oracle waypoint not executed yet (receding: 1 per plan)
            start, m = self._oracle_start + self._oracle_done, self.profile.max_blocks
            self._oracle_start, self._oracle_done, self._oracle_rid = start, 0, rid
            plan = Plan(self._oracle[start:start + m], ends=start + m >= len(self._oracle), decoder="scripted",
                        backbone_passes=0)
        else:
            plan = self.planner.plan(self._observation(self.sim.joint_positions(), ctl.last_command))
        self.policy_s += time.perf_counter() - t0
        self.counts["plans"] += 1
        self.counts["waypoints"] += len(plan.waypoints)
        self.passes.append(plan.backbone_passes)
        p = self.profile
        msg = SimpleNamespace(joint_names=list(p.config_names), gripper_names=list(p.gripper_names),
                              ends_plan=plan.ends, decoder=plan.decoder, backbone_passes=plan.backbone_passes,
                              waypoints=[SimpleNamespace(q=list(w.q), gripper_closed=list(w.gripper_closed),
                                                         duration=int(w.duration)) for w in plan.waypoints])
        reason = ctl.on_plan(msg, rid)
        if reason is not None:
            self.counts["plans_rejected"] += 1
            if len(self.errors) < 5:
                self.errors.append(f"plan rejected: {reason}")
            return False
        lp = self.planner.last_prefix if self.cfg.planner == "policy" else None
        self._plan_prefix = (rid, lp) if lp is not None else None
        return True

    def run(self, task: str, seed: int, until: Callable[[int, np.ndarray], bool] | None = None) -> dict:
        """One episode of (task, seed). ``until(step, command)``, asked after each control step whose command was
        sent, ends the episode early when it returns True (``handed_over`` in the result; the sim stays there)."""
        import mujoco  # after wayvla_sim.sim (it picks the headless GL backend first)

        BADQACC = mujoco.mjtWarning.mjWARN_BADQACC  # noqa: N806
        sim, cfg = self.sim, self.cfg
        t_start = time.perf_counter()
        self.instruction = sim.reset(task, seed)
        self._oracle = oracle_waypoints(sim, task, self.profile) if cfg.planner == "scripted" else []
        self._oracle_start, self._oracle_done, self._oracle_rid = 0, 0, None
        expert = expert_objects(sim, task, self.profile)  # which object each arm should go for
        budget = cfg.step_budget or sim.task.step_budget
        self.executor.generator.manual_seed(int(seed))  # the same flow noise for intact and erased runs of a seed
        if hasattr(self.planner, "generator"):
            self.planner.generator.manual_seed(int(seed))  # and the same sampled plans (temperature > 0)
        self.counts = dict(plans=0, plans_rejected=0, waypoints=0, segments=0, prefix_reused=0, nan_actions=0,
                           expert_errors=0, clamped_commands=0)
        self.errors: list[str] = []
        self.passes: list[int] = []
        self.policy_s = 0.0
        self._plan_prefix = None
        clock = [0.0]
        mode = "plan" if cfg.replan == "plan" else "wait"  # the executor's protocols: after the plan / receding
        ccfg = ControllerConfig(dt=1.0 / self.profile.control_hz, replan_mode=mode, planner_timeout_s=math.inf)
        ctl = Controller(ccfg, self.limits, self.plan_limits, self._submit, clock=lambda: clock[0])
        dt, spc = 1.0 / self.profile.control_hz, sim.steps_per_control
        lo, hi, vmax = self.limits.position_lo, self.limits.position_hi, self.limits.velocity
        pending: int | None = None
        bad_qacc = int(sim.data.warning[BADQACC].number)
        retry_at = -math.inf
        success, failure, last_cmd, handed_over = False, None, None, False
        max_step_ratio, out_of_limits, moving_ticks, steps = 0.0, 0, 0, 0
        reached = dict.fromkeys(sim.stages(), False)  # sub-goals met at any tick: where a failed episode got to
        closest = dict.fromkeys(sim.tcp_distances(), math.inf)
        by_arm = {a: dict.fromkeys(d, math.inf) for a, d in sim.arm_object_distances().items()}
        approaching = np.ones(len(by_arm), bool)  # per arm: not yet closed its gripper (robot.ARM_SIDES order)
        try:
            for steps in range(1, budget + 1):
                clock[0] = (steps - 1) * dt
                q = sim.joint_positions()
                if not np.all(np.isfinite(q)):
                    raise FloatingPointError("the simulation produced non-finite joint positions")
                ctl.on_joint_state(q, sim.time)
                if pending is not None and pending not in ctl.sent_ids:
                    pending = None  # the controller dropped the request (a hold); it asks anew when it resumes
                if pending is not None and clock[0] >= retry_at:
                    try:
                        accepted = self._deliver(ctl, pending)
                    except Exception as e:  # noqa: BLE001 - reported as the episode's failure
                        failure = "policy_error"
                        self.errors.append(f"planner: {e!r}")
                        break
                    if accepted:
                        pending = None
                    else:
                        retry_at = clock[0] + RETRY_S
                out = ctl.tick()
                if out.request_id is not None:
                    pending = out.request_id
                    retry_at = -math.inf
                if out.command is not None:
                    cmd = out.command
                    out_of_limits += int(np.any(cmd < lo - 1e-9) or np.any(cmd > hi + 1e-9))
                    if last_cmd is not None:
                        max_step_ratio = max(max_step_ratio, float(np.max(np.abs(cmd - last_cmd) / (vmax * dt))))
                    last_cmd = cmd
                    self.counts["clamped_commands"] += int(sim.set_command(cmd) > 0)
                moving_ticks += out.status.phase == "moving"
                sim.step(spc)
                if sim.data.warning[BADQACC].number > bad_qacc:
                    raise FloatingPointError("MuJoCo reported an unstable simulation (bad qacc) and reset the state")
                for k, v in sim.stages().items():
                    reached[k] |= v
                for k, v in sim.tcp_distances().items():
                    closest[k] = min(closest[k], v)
                if last_cmd is not None:  # an arm's approach ends where its gripper is first commanded closed
                    approaching &= ~self.profile.gripper_closed(last_cmd[self.profile.n_config:])
                if approaching.any():  # once both arms have closed, nothing is left to measure
                    for (a, d), on in zip(sim.arm_object_distances().items(), approaching, strict=True):
                        if on:
                            by_arm[a] = {k: min(by_arm[a][k], v) for k, v in d.items()}
                if sim.success():
                    success = True
                    break
                if until is not None and last_cmd is not None and until(steps, last_cmd):
                    handed_over = True
                    break
        except Exception as e:  # noqa: BLE001 - a physics failure ends the episode, the evaluation goes on
            failure = "sim_error"
            self.errors.append(f"sim: {e!r}")
        if not success and failure is None and not handed_over:
            failure = "nan_action" if self.counts["nan_actions"] or self.counts["expert_errors"] else \
                "invalid_plan" if self.counts["plans_rejected"] else "timeout"
        return {"task": task, "seed": int(seed), "success": success, "failure": None if success else failure,
                "steps": steps, "step_budget": budget, "sim_time_s": round(sim.time, 3),
                "erase_endpoint": cfg.erase_endpoint, **self.counts,
                "mean_backbone_passes": float(np.mean(self.passes)) if self.passes else 0.0,
                "duty_cycle": moving_ticks / max(steps, 1), "max_command_step_ratio": round(max_step_ratio, 4),
                "commands_out_of_limits": out_of_limits, "unsafe_commands_refused": ctl.unsafe_commands,
                "holds": ctl.status.holds, "wall_s": round(time.perf_counter() - t_start, 3),
                "policy_s": round(self.policy_s, 3), "stages": reached,
                "closest_tcp_m": {k: round(v, 4) for k, v in closest.items()}, "errors": self.errors[:5],
                "approach": {a: {"expert": expert[a], "closest": min(d, key=d.get),
                                 "closest_m": round(min(d.values()), 4)} for a, d in by_arm.items()},
                "handed_over": handed_over}
