"""Executor node: the 30 Hz control loop that turns waypoint plans into joint commands.

A thin ROS wrapper around `controller.Controller` (segment state machine, replanning, holds) and the
policy's expert. The expert runs in a worker process (`wayvla_core.control.expert_worker`: its own interpreter,
fed through pipes, loaded from the same `checkpoint` spec), so inference never holds the GIL this loop needs; a
worker that stalls or dies is a hold with the reason in the log, then a restart. The control process asks for a
higher priority where the OS allows it (`control_nice`, `control_rt_priority`); the worker runs at `expert_nice`
(default 0, never below a user's own jobs). With a policy object handed in (the co-located mode shares the
planner's model and its prefix) or `expert_process:=false`, the expert runs on a worker thread of this process
instead. The timer and the inputs have callback groups of their own (they matter where the node is composed into
a multi-threaded executor; `wayvla_ros.run` spins one thread).

Outputs: `/wayvla/joint_command` (sensor_msgs/JointState, all 16 names, one per tick), optionally the
same stream as trajectory_msgs/JointTrajectory (one point per tick) for a ros2_control joint trajectory
controller, `/wayvla/plan_request`, `/wayvla/executor_state` (every tick), `/wayvla/plan_rejected`.
Service `~/enable` (std_srvs/SetBool) stops (smoothly) and resumes motion.
"""

from __future__ import annotations

import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from types import SimpleNamespace
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from wayvla_core.control.controller import REPLAN_MODES, Controller, ControllerConfig, ExpertJob, ExpertResult
from wayvla_core.control.expert_worker import (
    ExpertWorker,
    ExpertWorkerError,
    WorkerJob,
    WorkerSpec,
    raise_priority,
    warm_up,
)
from wayvla_core.control.validation import PlanLimits
from wayvla_core.profiles import get_profile
from wayvla_core.types import COMPILE_MODES, Observation
from wayvla_msgs.msg import ExecutorState, PlanRejection, PlanRequest, WaypointPlan
from wayvla_ros.convert import ConversionError, image_to_rgb, joint_positions, seconds_from_stamp
from wayvla_ros.fast_exit import load_interruptibly, main_fast
from wayvla_ros.latency import MODES, LatencyInjection
from wayvla_ros.params import Param, declare_params, policy_params
from wayvla_ros.policy_factory import PolicyLoadError, make_policies, resolve_cameras
from wayvla_ros.qos import LATCHED, RELIABLE, SENSOR

# Plans are rare, but every one must be validated and counted even when many arrive at once.
PLAN_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      durability=DurabilityPolicy.VOLATILE)


PARAMS = policy_params("expert") + [
    Param("control_rate_hz", 30.0, "control loop rate", min=1.0, max=1000.0),
    Param("replan_mode", "wait", "wait / overlap: receding-horizon replanning (after each plan's first segment); "
          "plan: after the plan is used up", choices=REPLAN_MODES),
    Param("lookahead_ticks", 0, "start the next segment's expert this many ticks before the segment ends; 0 = off",
          min=0, max=32),
    Param("lookahead_adaptive", True, "with look-ahead on, start it earlier when the expert's last calls took longer "
          "than lookahead_ticks (a slower or busier machine)"),
    Param("smoother_lead_ticks", 3, "ruckig is steered to the expert's action this many ticks ahead (arriving at "
          "rest): larger follows a fast stream more closely, 0 = the current action", min=0, max=16),
    Param("stale_joint_state_s", 0.1, "joint states older than this make the executor hold", min=0.001, max=10.0),
    Param("planner_timeout_s", 5.0, "no plan this long after a request makes the executor hold",
          min=0.01, max=600.0),
    Param("resync_threshold", 0.5, "measured state this far (rad) from the command: resynchronise and replan",
          min=0.001, max=10.0),
    Param("expert_delay_ms", 0.0, "latency added to every expert call (latency studies), ms", min=0.0, max=60000.0),
    Param("expert_delay_jitter_ms", 0.0, "std of the sampled expert delay; 0 = fixed, ms", min=0.0, max=60000.0),
    Param("expert_delay_mode", "add", "add: sleep the delay after the expert; pad: until expert + sleep = delay",
          choices=MODES),
    Param("command_topic", "/wayvla/joint_command", "sensor_msgs/JointState command stream"),
    Param("trajectory_topic", "", "also publish trajectory_msgs/JointTrajectory (one point per tick) here; "
          "empty = off (e.g. /position_joint_trajectory_controller/joint_trajectory). With '{arm}' in it, one "
          "topic per arm (left/right), each with that arm's joints (and gripper): one controller per arm"),
    Param("trajectory_include_grippers", False, "include the gripper joints in the JointTrajectory"),
    Param("denoise_steps", 0, "Euler steps of the expert's flow (latency against accuracy); 0 = the checkpoint's "
          "num_denoise_steps", min=0, max=1000),
    Param("expert_process", True, "run the expert in a worker process (its own interpreter, so inference never "
          "holds this loop's GIL); false = a thread of this process"),
    Param("expert_timeout_s", 2.0, "an expert answer later than this is a stalled worker process: hold, kill and "
          "restart it", min=0.05, max=600.0),
    Param("expert_compile", "onnx", "the expert's Euler steps: onnx = one step and the prefix exported to ONNX "
          "Runtime (5-17 s the first time, read back from ~/.cache/wayvla/onnx later), or through torch.compile "
          "(fused C++ loops): step = one step compiled (1.1 x; a start ~5 s longer, 21 s the first time on a "
          "machine), loop = all steps as one graph (1.17 x; 5-19 s, 2-4 min the first time), or eager; compiled "
          "before the expert is ready and checked against eager, which runs instead, with the reason in the log, "
          "where it cannot",
          choices=COMPILE_MODES),
    Param("expert_nice", 0, "niceness of the expert worker process (0: a user's own jobs; the control loop is raised "
          "above it where the OS allows: control_nice / control_rt_priority)", min=0, max=19),
    Param("control_nice", -5, "niceness of the control loop where the OS allows it (< 0 needs CAP_SYS_NICE); "
          "0 = leave it", min=-20, max=19),
    Param("control_rt_priority", 0, "SCHED_FIFO priority of the control loop where the OS allows it; 0 = off",
          min=0, max=99),
]


class ExecutorNode(Node):
    def __init__(self, policy: Any | None = None, name: str = "executor") -> None:
        super().__init__(name)
        self.params = p = declare_params(self, PARAMS)
        self.profile = get_profile(p["profile"])
        limits = self.profile.limits()
        self.delay = LatencyInjection(p["expert_delay_ms"], p["expert_delay_jitter_ms"], p["expert_delay_mode"],
                                      p["seed"] + 1)
        self.worker: ExpertWorker | None = None
        self.priority = "unchanged (the expert shares this process)"
        if policy is None and p["expert_process"]:
            # the expert in its own process; this one never imports torch. The priority first (this thread's, so
            # the executor's threads started later inherit it), then the worker at expert_nice: not below a user's
            # own jobs, where it starved (one busy loop: expert 1.1 s at nice 5 against 0.5 s at 0, median)
            self.priority = raise_priority(p["control_nice"], p["control_rt_priority"])
            nice = p["expert_nice"]
            self.worker = ExpertWorker(
                WorkerSpec(p["checkpoint"], p["profile"], p["seed"], p["torch_threads"], p["denoise_steps"],
                           nice, self.delay if self.delay.active else None, compile=p["expert_compile"]),
                timeout_s=p["expert_timeout_s"], log=lambda line: self.get_logger().info(line),
                # a first compile on a loaded machine is minutes of progress, not a hung start
                start_timeout_s={"eager": 180.0, "onnx": 300.0}.get(p["expert_compile"], 900.0))
            try:
                info = load_interruptibly(lambda: self.worker.start(should_stop=lambda: not self.context.ok()),
                                          self.context)
            except ExpertWorkerError as e:  # it could not load the policy: a bad checkpoint parameter, exit 2
                raise PolicyLoadError(f"parameter 'checkpoint': {e}") from None
            self.expert = SimpleNamespace(cameras=info["cameras"], steps=info.get("steps") or "n/a")
        else:
            self.expert = policy if policy is not None else load_interruptibly(lambda: make_policies(
                p["checkpoint"], ("executor",), p["profile"], p["seed"], p["torch_threads"])["executor"],
                self.context)
            if p["denoise_steps"]:
                if hasattr(self.expert, "steps"):
                    self.expert.steps = p["denoise_steps"]
                else:
                    self.get_logger().warning(f"denoise_steps {p['denoise_steps']} ignored: the policy "
                                              f"{type(self.expert).__name__} has no Euler steps to set")
            if p["expert_compile"] != "eager" and hasattr(self.expert, "compile"):
                # the expert's steps (and with onnx the prefix: a shared model's planner prefill is that one),
                # compiled by a warm-up call here, not on the first segment
                self.expert.compile(p["expert_compile"])
                self.get_logger().info(f"expert inference: a warm-up call compiles it ({p['expert_compile']}; "
                                       "seconds)")
                load_interruptibly(lambda: warm_up(self.expert, self.profile), self.context)  # stoppable meanwhile
                self.get_logger().info(f"expert inference: {self.expert.compile_status}")
        p["cameras"] = resolve_cameras(self.expert, p["cameras"])
        self.dt = 1.0 / p["control_rate_hz"]
        cfg = ControllerConfig(dt=self.dt, replan_mode=p["replan_mode"], lookahead_ticks=p["lookahead_ticks"],
                               lookahead_adaptive=p["lookahead_adaptive"], smoother_lead_ticks=p["smoother_lead_ticks"],
                               stale_joint_state_s=p["stale_joint_state_s"], planner_timeout_s=p["planner_timeout_s"],
                               resync_threshold=p["resync_threshold"])
        n = self.profile.n_config
        plan_limits = PlanLimits(self.profile.config_names, self.profile.gripper_names, limits.position_lo[:n],
                                 limits.position_hi[:n], self.profile.max_duration, self.profile.max_blocks)
        self.ctl = Controller(cfg, limits, plan_limits, self._submit_expert)
        self.prefix_for = None  # co-located mode: (request_id, state) -> the planner's prefix of that plan
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        if self.worker is None:
            # GIL hand-off: with the expert computing on its worker thread, the control thread gets the GIL within
            # 1 ms instead of CPython's default 5 ms switch interval. (SCHED_FIFO for the control threads was
            # tried and made jitter far worse: an RT thread waiting for the GIL held by the normal-priority worker.)
            sys.setswitchinterval(0.001)
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="expert")
        self._images: dict[str, Image] = {}
        self.instruction = ""
        self._last_reject_log = 0.0
        inputs = MutuallyExclusiveCallbackGroup()
        # Joint states have a group of their own: a flood of plans (or images) must not delay them.
        self.create_subscription(JointState, "/joint_states", self._on_joint_state, SENSOR,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(WaypointPlan, "/wayvla/plan", self._on_plan, PLAN_QOS, callback_group=inputs)
        for cam in p["cameras"]:
            self.create_subscription(Image, f"/camera/{cam}/image_raw",
                                     lambda msg, cam=cam: self._images.__setitem__(cam, msg), SENSOR,
                                     callback_group=inputs)
        self.create_subscription(String, "/wayvla/instruction", self._on_instruction, LATCHED, callback_group=inputs)
        self.command_pub = self.create_publisher(JointState, p["command_topic"], RELIABLE)
        self.trajectory_pubs = self._trajectory_publishers(p["trajectory_topic"])
        self.request_pub = self.create_publisher(PlanRequest, "/wayvla/plan_request", RELIABLE)
        self.last_request: PlanRequest | None = None
        self.request_subscribers = 0  # matched subscriptions of the request topic at the last tick
        self.state_pub = self.create_publisher(ExecutorState, "/wayvla/executor_state", RELIABLE)
        self.reject_pub = self.create_publisher(PlanRejection, "/wayvla/plan_rejected", PLAN_QOS)
        self.create_service(SetBool, "~/enable", self._on_enable)
        self.timer = self.create_timer(self.dt, self._tick, callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(
            f"executor serving /wayvla/plan -> {p['command_topic']} at {p['control_rate_hz']:.0f} Hz "
            f"(replan_mode={p['replan_mode']}, lookahead_ticks={p['lookahead_ticks']}, "
            f"denoise_steps={getattr(self.expert, 'steps', 'n/a')}, expert "
            + (f"in worker process {self.worker.pid}, control priority {self.priority}" if self.worker else
               "in this process")
            + (f", trajectory on {', '.join(t for t, _, _ in self.trajectory_pubs)}" if self.trajectory_pubs else "")
            + (f", expert delay {p['expert_delay_ms']:.0f} ms ({p['expert_delay_mode']})" if self.delay.active else "")
            + ")")

    # ------------------------------------------------------------------ inputs
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            q = joint_positions(msg, self.profile.joint_names)
        except ConversionError as e:
            self.get_logger().warning(f"ignoring a joint state: {e}", throttle_duration_sec=5.0)
            return
        stamp = seconds_from_stamp(msg.header.stamp)
        with self._lock:
            self.ctl.on_joint_state(q, stamp if stamp > 0 else None)

    def _on_instruction(self, msg: String) -> None:
        self.instruction = msg.data

    def _on_plan(self, msg: WaypointPlan) -> None:
        with self._lock:
            reason = self.ctl.on_plan(msg, int(msg.request_id))
            rejected = self.ctl.status.plans_rejected
        if reason is None:
            return
        out = PlanRejection(request_id=msg.request_id, reason=reason)
        out.header.stamp = self.get_clock().now().to_msg()
        self.reject_pub.publish(out)
        now = time.monotonic()
        if now - self._last_reject_log > 1.0:  # every rejection is counted and published; the log is rate-limited
            self._last_reject_log = now
            self.get_logger().warning(f"rejected plan {msg.request_id} (#{rejected}): {reason}")

    def _on_enable(self, req: SetBool.Request, res: SetBool.Response) -> SetBool.Response:
        with self._lock:
            self.ctl.set_enabled(req.data)
        res.success, res.message = True, "motion enabled" if req.data else "motion disabled: holding"
        self.get_logger().info(res.message)
        return res

    # ------------------------------------------------------------------ expert (worker thread)
    def _submit_expert(self, job: ExpertJob) -> Future:
        images = dict(self._images)  # messages captured now
        if self.worker is None:  # converted on the worker thread
            return self._pool.submit(self._run_expert, job, images, self.instruction)
        try:  # the worker process gets plain arrays (a copy of each image, ~0.1 ms)
            missing = [c for c in self.params["cameras"] if c not in images]
            if missing:
                raise RuntimeError(f"no image yet from cameras {missing}")
            closed = None if job.command is None else \
                self.profile.gripper_closed(job.command[self.profile.n_config:])
            return self.worker.submit(WorkerJob({c: image_to_rgb(images[c]) for c in self.params["cameras"]},
                                                self.instruction, job.state, job.waypoint, closed, time.time()))
        except Exception as e:  # noqa: BLE001 - a bad image is an expert failure: the controller holds
            fut: Future = Future()
            fut.set_exception(e)
            return fut

    def _run_expert(self, job: ExpertJob, images: dict[str, Image], instruction: str) -> ExpertResult:
        t0 = time.perf_counter()
        missing = [c for c in self.params["cameras"] if c not in images]
        if missing:
            raise RuntimeError(f"no image yet from cameras {missing}")
        closed = None if job.command is None else self.profile.gripper_closed(job.command[self.profile.n_config:])
        obs = Observation(images={c: image_to_rgb(images[c]) for c in self.params["cameras"]}, state=job.state,
                          instruction=instruction, stamp_s=time.time(), gripper_closed=closed)
        kwargs, state = {}, job.state
        if job.index == 0 and not job.lookahead and callable(self.prefix_for):
            prefix = self.prefix_for(job.request_id, job.state)  # co-located: the planner's prefix K/V
            if prefix is not None:
                kwargs["prefix"], state = prefix, prefix.state  # within tolerance of the measured state
        actions = np.asarray(self.expert.actions(obs, instruction, state, job.waypoint, **kwargs))
        self.delay.sleep_after(time.perf_counter() - t0)
        return ExpertResult(actions, 1000.0 * (time.perf_counter() - t0))

    # ------------------------------------------------------------------ the control tick
    def _tick(self) -> None:
        now = self.get_clock().now().to_msg()  # the tick's time (ExecutorState stamp): taken before any work
        waiting = [c for c in self.params["cameras"] if c not in self._images]
        with self._lock:
            if waiting:  # the expert cannot run without its cameras: do not start
                out = None
            else:
                out = self.ctl.tick()
        if out is None:
            st = ExecutorState(phase=ExecutorState.PHASE_IDLE, hold_reason=f"waiting for cameras {waiting}")
            st.header.stamp = now
            self.state_pub.publish(st)
            return
        if out.command is not None:
            cmd = JointState(name=list(self.profile.joint_names), position=out.command.tolist())
            cmd.header.stamp = now
            self.command_pub.publish(cmd)
            for _, pub, idx in self.trajectory_pubs:
                pub.publish(self._trajectory(out.command, idx))
        if out.request_id is not None:
            self.last_request = PlanRequest(request_id=out.request_id, instruction="")
            self.last_request.header.stamp = now
            self.request_pub.publish(self.last_request)
        # A request published before the planner subscribed reached no one (a volatile topic) and the executor
        # would hold for planner_timeout_s before asking again: when a subscriber joins, the open request goes
        # out once more (a planner answers by id; a second answer to the same id is ignored).
        subscribers = self.request_pub.get_subscription_count()
        if subscribers > self.request_subscribers and self.last_request is not None \
                and self.last_request.request_id in self.ctl.sent_ids:
            self.request_pub.publish(self.last_request)
        self.request_subscribers = subscribers
        s = out.status
        st = ExecutorState(phase=s.phase, hold_reason=s.hold_reason, request_id=s.request_id,
                           waypoint_index=s.waypoint_index, segment_tick=s.segment_tick,
                           expert_latency_ms=float(s.expert_latency_ms), lookahead=s.lookahead,
                           plans_rejected=s.plans_rejected, holds=s.holds, commands_sent=s.commands_sent)
        st.header.stamp = now
        self.state_pub.publish(st)
        for line in out.log:
            self.get_logger().info(line)

    def _trajectory_publishers(self, topic: str) -> list[tuple[str, Any, list[int]]]:
        """(topic, publisher, indices into the action vector) for the JointTrajectory stream."""
        if not topic:
            return []
        names = self.profile.joint_names
        grippers = self.params["trajectory_include_grippers"]
        groups = {"": [i for i, nm in enumerate(names) if grippers or nm in self.profile.config_names]}
        if "{arm}" in topic:
            groups = {arm: [i for i in groups[""] if names[i].startswith(f"{arm}_")] for arm in ("left", "right")}
        return [(topic.replace("{arm}", arm), self.create_publisher(JointTrajectory, topic.replace("{arm}", arm),
                                                                    RELIABLE), idx) for arm, idx in groups.items()]

    def _trajectory(self, command: np.ndarray, idx: list[int]) -> JointTrajectory:
        """One point, reached one tick from now: what a joint trajectory controller streams best."""
        state = self.ctl.smoother.state
        vel = state.velocity[idx] if state is not None else np.zeros(len(idx))
        ns = int(round(self.dt * 1e9))
        point = JointTrajectoryPoint(positions=command[idx].tolist(), velocities=np.asarray(vel).tolist(),
                                     time_from_start=Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000))
        # header.stamp 0 = start on receipt
        return JointTrajectory(joint_names=[self.profile.joint_names[i] for i in idx], points=[point])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        if self.worker is not None:
            self.worker.close()
            # printed, not logged: on a stop signal the context (and so /rosout) is already shut down
            print(f"[executor] {self.worker.stats.summary()}", file=sys.stderr, flush=True)


def main() -> None:
    main_fast(ExecutorNode)
