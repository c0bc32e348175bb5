"""Sim bridge node: plays the dual-arm robot in MuJoCo, in real time, over the robot's own topics.

Publishes `/joint_states` (16 joints, position + velocity, SENSOR QoS, `joint_state_rate_hz`),
`/camera/<cam>/image_raw` (rgb8, SENSOR QoS, `camera_rate_hz` each), `/wayvla/instruction`
(LATCHED: at start and after every reset) and, with `publish_clock`, `/clock`. Subscribes
`/wayvla/joint_command` (JointState by name; a subset of the joints may be commanded, the others
keep their targets). Services `/sim/reset` (ResetTask) and `/sim/task_status` (TaskStatus).

Bad commands (unknown or repeated names, lengths that differ, non-finite values) are rejected
with a throttled warning; targets beyond the joint limits are clamped. The counts are in the
`message` of `/sim/task_status`, as space-separated `key=value` pairs:
`real_time_factor=… commands_accepted=… commands_rejected=… targets_clamped=… frames_rendered=…
frames_dropped=… lag_resets=… first_success_step=…` (see `realtime.Counters`; the last is the control step at which
the task's success check first held since the reset, -1 if not yet: `success` says only whether it holds now).

Stamps: with `publish_clock` false (default) headers carry the node's clock (wall time), so nodes
that check staleness need no sim-time setup; with it true they carry the simulated clock (monotonic
across resets), also published on `/clock`, for nodes run with `use_sim_time:=true`.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String

from wayvla_core.profiles import get_profile
from wayvla_msgs.srv import ResetTask, TaskStatus
from wayvla_ros.convert import ConversionError, image_msg, joint_state_msg, joint_targets, stamp_from_seconds
from wayvla_ros.params import Param, declare_params
from wayvla_ros.qos import LATCHED, RELIABLE, SENSOR
from wayvla_ros.run import main_for
from wayvla_sim.realtime import MirrorRenderer, SimRunner
from wayvla_sim.sim import TASKS, DualArmSim

CAMERAS = get_profile("dual_arm").camera_names


def _check_cameras(value: list) -> str | None:
    bad = [c for c in value if c not in CAMERAS]
    if bad or len(set(value)) != len(value):
        return f"cameras must be distinct names among {list(CAMERAS)} (got {bad or value})"
    return None


PARAMS = [
    Param("task", "pepper_banana", "task loaded at start", choices=tuple(TASKS)),
    Param("seed", 0, "initial-state seed", min=0),
    Param("real_time_factor", 1.0, "simulated seconds per wall-clock second", min=0.01, max=100.0),
    Param("joint_state_rate_hz", 100.0, "/joint_states publish rate, per simulated second", min=1.0, max=600.0),
    Param("camera_rate_hz", 10.0, "image publish rate per camera, per simulated second", min=0.1, max=60.0),
    Param("image_size", 224, "rendered image width and height, pixels", min=16, max=1024),
    Param("cameras", list(CAMERAS), "cameras rendered and published", check=_check_cameras),
    Param("publish_clock", False, "publish /clock and stamp messages with simulated time"),
]


class SimBridgeNode(Node):
    def __init__(self) -> None:
        super().__init__("sim_bridge")
        p = self.params = declare_params(self, PARAMS)
        cameras = tuple(p["cameras"])
        make_sim = lambda: DualArmSim(image_size=p["image_size"], cameras=cameras)  # noqa: E731
        # The slow part first (scene compile, GL context): the node shows up on the graph ready to serve.
        self.runner = SimRunner(make_sim(), real_time_factor=p["real_time_factor"],
                                joint_state_hz=p["joint_state_rate_hz"],
                                camera_hz=dict.fromkeys(cameras, p["camera_rate_hz"]),
                                on_joint_state=self._publish_joint_state, on_image=self._publish_image,
                                renderer=MirrorRenderer(make_sim) if cameras else None)
        instruction = self.runner.reset(p["task"], p["seed"])
        self.runner.warm_up()
        self.joint_state_pub = self.create_publisher(JointState, "/joint_states", SENSOR)
        self.image_pubs = {c: self.create_publisher(Image, f"/camera/{c}/image_raw", SENSOR) for c in cameras}
        self.instruction_pub = self.create_publisher(String, "/wayvla/instruction", LATCHED)
        self.clock_pub = self.create_publisher(Clock, "/clock", SENSOR) if p["publish_clock"] else None
        self.create_subscription(JointState, "/wayvla/joint_command", self._on_command, RELIABLE)
        self.create_service(ResetTask, "/sim/reset", self._on_reset)
        self.create_service(TaskStatus, "/sim/task_status", self._on_status)
        self.instruction_pub.publish(String(data=instruction))
        self.runner.start()
        # Reports trouble from the physics/render threads. Also keeps the executor waking up, so a
        # Python-level SIGTERM handler gets to run (a wait set with nothing due blocks in C forever).
        self._lag_resets_seen, self._render_error_seen = 0, ""
        self.create_timer(0.2, self._watch)
        self.get_logger().info(
            f"sim bridge running task {p['task']} seed {p['seed']} at real-time factor {p['real_time_factor']}: "
            f"/joint_states {p['joint_state_rate_hz']} Hz, cameras {list(cameras)} at {p['camera_rate_hz']} Hz, "
            f"{p['image_size']} px; instruction: {self.runner.instruction!r}")

    # ------------------------------------------------------------------ publishing (physics/render threads)
    def _stamp(self, clock: float) -> Time:
        return stamp_from_seconds(clock) if self.clock_pub is not None else self.get_clock().now().to_msg()

    def _publish_joint_state(self, clock: float, q: np.ndarray, dq: np.ndarray) -> None:
        if not self.context.ok():
            return
        try:
            stamp = self._stamp(clock)
            self.joint_state_pub.publish(joint_state_msg(self.runner.names, q, dq, stamp))
            if self.clock_pub is not None:
                self.clock_pub.publish(Clock(clock=stamp))
        except Exception as e:  # noqa: BLE001 - shutting down under us must not kill the physics thread
            if self.context.ok():
                self.get_logger().error(f"publishing /joint_states failed: {e}", throttle_duration_sec=5.0)

    def _publish_image(self, camera: str, clock: float, rgb: np.ndarray) -> None:
        if not self.context.ok():
            return
        try:
            self.image_pubs[camera].publish(image_msg(rgb, self._stamp(clock), f"{camera}_camera"))
        except Exception as e:  # noqa: BLE001
            if self.context.ok():
                self.get_logger().error(f"publishing {camera} image failed: {e}", throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ callbacks (executor threads)
    def _on_command(self, msg: JointState) -> None:
        try:
            indices, positions = joint_targets(msg, self.runner.index)
        except ConversionError as e:
            self.runner.reject()
            self.get_logger().warn(f"rejected joint command ({self.runner.counters.commands_rejected} so far): {e}",
                                   throttle_duration_sec=1.0)
            return
        if n := self.runner.command(indices, positions):
            self.get_logger().warn(f"clamped {n} joint targets to the joint limits "
                                   f"({self.runner.counters.targets_clamped} so far)", throttle_duration_sec=1.0)

    def _on_reset(self, request: ResetTask.Request, response: ResetTask.Response) -> ResetTask.Response:
        try:
            response.instruction = self.runner.reset(request.task, int(request.seed))
        except ValueError as e:
            response.success = False
            response.message = f"reset to task {request.task!r} seed {request.seed} failed: {e}; tasks: {list(TASKS)}"
            self.get_logger().warn(response.message)
            return response
        response.success = True
        response.message = f"reset to task {request.task} seed {request.seed}"
        self.instruction_pub.publish(String(data=response.instruction))
        self.get_logger().info(f"{response.message}: {response.instruction!r}")
        return response

    def _on_status(self, request: TaskStatus.Request, response: TaskStatus.Response) -> TaskStatus.Response:
        s = self.runner.status()
        response.task, response.seed, response.success = s["task"], s["seed"], s["success"]
        response.steps, response.step_budget, response.sim_time = s["steps"], s["step_budget"], s["sim_time"]
        first = s["first_success_step"]
        response.message = (f"real_time_factor={s['real_time_factor']:.3f} {s['counters'].summary()} "
                            f"first_success_step={-1 if first is None else first}")  # -1: not solved since the reset
        return response

    def _watch(self) -> None:
        c, err = self.runner.counters, self.runner.physics_error or self.runner.render_error
        if c.lag_resets > self._lag_resets_seen:
            self._lag_resets_seen = c.lag_resets
            self.get_logger().warn(f"physics fell more than {self.runner.pacer.max_lag_s} s behind wall-clock time and "
                                   f"dropped the backlog ({c.lag_resets} times so far); the machine is too busy for "
                                   f"real_time_factor {self.params['real_time_factor']}", throttle_duration_sec=5.0)
        if err and err != self._render_error_seen:
            self._render_error_seen = err
            self.get_logger().error(f"simulation thread failed: {err}", throttle_duration_sec=5.0)

    def close(self) -> None:
        self.runner.stop()


def main() -> None:
    main_for(SimBridgeNode)
