"""Planner node: keeps the latest observation and answers PlanRequests with WaypointPlans.

Decoding runs on a worker thread so images and joint states keep arriving while a plan is decoded;
requests that arrive meanwhile are coalesced to the newest (older ones get no answer). Each plan
carries the request id, the observation stamp, the decoder, the serial backbone passes and the
timings (request received, decode start, decode end); latency injection (`injected_delay_*`)
replays a slower planner's latency for studies.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String

from wayvla_core.control.expert_worker import blank_observation
from wayvla_core.profiles import get_profile
from wayvla_core.types import PLANNER_COMPILE_MODES, VALUE_BINS, Observation, Plan
from wayvla_msgs.msg import PlanRequest, WaypointPlan
from wayvla_ros.convert import ConversionError, image_to_rgb, joint_positions, seconds_from_stamp
from wayvla_ros.fast_exit import load_interruptibly, main_fast
from wayvla_ros.latency import MODES, LatencyInjection
from wayvla_ros.params import Param, declare_params, policy_params
from wayvla_ros.plan_msgs import plan_to_msg
from wayvla_ros.policy_factory import make_policies, resolve_cameras
from wayvla_ros.qos import LATCHED, RELIABLE, SENSOR

PARAMS = policy_params("planner") + [
    Param("decoder", "block_ar", "plan decoder", choices=("block_ar", "token_ar")),
    Param("temperature", 0.0, "sampling temperature; 0 = greedy", min=0.0, max=10.0),
    Param("value_bins", "mode", "a greedy decode's bin of each value slot: the most probable or the median",
          choices=VALUE_BINS),
    Param("injected_delay_ms", 0.0, "latency added to every plan (latency studies), ms", min=0.0, max=60000.0),
    Param("injected_delay_jitter_ms", 0.0, "std of the sampled injected delay; 0 = fixed, ms", min=0.0, max=60000.0),
    Param("injected_delay_mode", "add", "add: sleep the delay after decoding; pad: sleep until decode + sleep = delay",
          choices=MODES),
    Param("command_topic", "/wayvla/joint_command", "the executor's sensor_msgs/JointState commands: the planner "
          "reads the commanded gripper state from them (a gripper closed on an object measures open)"),
    Param("planner_compile", "onnx", "the prefill and the decode passes: onnx = the prefill and each pass length "
          "exported to ONNX Runtime by a warm-up plan at start (5-17 s each the first time, read back from "
          "~/.cache/wayvla/onnx later), checked against eager, which runs instead where it cannot (the reason in "
          "the log); or eager",
          choices=PLANNER_COMPILE_MODES),
]


class PlannerNode(Node):
    def __init__(self, policy: Any | None = None, name: str = "planner", context: Any | None = None) -> None:
        super().__init__(name, context=context)
        self.params = p = declare_params(self, PARAMS)
        self.profile = get_profile(p["profile"])
        self.planner = policy if policy is not None else load_interruptibly(lambda: make_policies(
            p["checkpoint"], ("planner",), p["profile"], p["seed"], p["torch_threads"])["planner"], self.context)
        if hasattr(self.planner, "temperature"):
            self.planner.temperature = p["temperature"]
        if hasattr(self.planner, "value_bins"):
            self.planner.value_bins = p["value_bins"]
        if not getattr(self.planner, "deferred", False):  # co-located: resolved once the shared model is built
            p["cameras"] = resolve_cameras(self.planner, p["cameras"])
            self._compile(p["planner_compile"])
        self.delay = LatencyInjection(p["injected_delay_ms"], p["injected_delay_jitter_ms"], p["injected_delay_mode"],
                                      p["seed"])
        self.on_plan_decoded = None  # co-located mode: called with (request_id, Plan, Observation | None)
        self.requests_received = self.requests_coalesced = self.plans_sent = 0
        self._lock = threading.Condition()
        self._pending: tuple[PlanRequest, float] | None = None
        self._images: dict[str, Image] = {}
        self._joint_state: JointState | None = None
        self._joint_state_recv = 0.0
        self._command: JointState | None = None
        self.instruction = ""
        self._stop = False
        sensors = MutuallyExclusiveCallbackGroup()
        # the cameras the policy reads (co-located: not known before the shared model is built, so all of them)
        cameras = self.profile.camera_names if getattr(self.planner, "deferred", False) else p["cameras"]
        for cam in cameras:
            self.create_subscription(Image, f"/camera/{cam}/image_raw",
                                     lambda msg, cam=cam: self._images.__setitem__(cam, msg), SENSOR,
                                     callback_group=sensors)
        self.create_subscription(JointState, "/joint_states", self._on_joint_state, SENSOR, callback_group=sensors)
        # only the newest command matters (the gripper state it holds): best effort, like a sensor stream
        self.create_subscription(JointState, p["command_topic"], self._on_command, SENSOR, callback_group=sensors)
        self.create_subscription(String, "/wayvla/instruction", self._on_instruction, LATCHED)
        self.create_subscription(PlanRequest, "/wayvla/plan_request", self._on_request, RELIABLE)
        self.plan_pub = self.create_publisher(WaypointPlan, "/wayvla/plan", RELIABLE)
        self._worker = threading.Thread(target=self._work, name="planner-decode", daemon=True)
        self._worker.start()
        self.get_logger().info(f"planner serving /wayvla/plan_request -> /wayvla/plan (decoder={p['decoder']}, "
                               f"cameras={p['cameras']}, checkpoint={p['checkpoint'] or 'default'}"
                               + (f", injected delay {p['injected_delay_ms']:.0f}+-"
                                  f"{p['injected_delay_jitter_ms']:.0f} ms ({p['injected_delay_mode']})"
                                  if self.delay.active else "") + ")")

    def _compile(self, mode: str) -> None:
        """The passes through ONNX Runtime where asked: exported by a warm-up plan now, not on the first request."""
        if mode == "eager" or not hasattr(self.planner, "compile"):
            return
        self.planner.compile(mode)
        self.get_logger().info(f"planner passes: a warm-up plan exports them ({mode}; seconds)")
        obs = blank_observation(self.planner.model.cfg, self.profile)
        # seconds: a node stopped meanwhile ends now, not after the export (as while its model loads)
        load_interruptibly(lambda: self.planner.plan(obs, decoder=self.params["decoder"]), self.context)
        self.get_logger().info(f"planner passes: {self.planner.compile_status}")

    # ------------------------------------------------------------------ callbacks (never block)
    def _on_joint_state(self, msg: JointState) -> None:
        self._joint_state, self._joint_state_recv = msg, time.time()

    def _on_command(self, msg: JointState) -> None:
        self._command = msg

    def _on_instruction(self, msg: String) -> None:
        self.instruction = msg.data
        self.get_logger().info(f"instruction: {msg.data!r}")

    def _on_request(self, msg: PlanRequest) -> None:
        now = time.time()
        with self._lock:
            self.requests_received += 1
            if self._pending is not None:
                self.requests_coalesced += 1  # an older request waiting behind the running decode is dropped
            self._pending = (msg, now)
            self._lock.notify()
        self.get_logger().debug(f"plan request {msg.request_id} received")

    # ------------------------------------------------------------------ worker
    def _work(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and not self._stop:
                    self._lock.wait(timeout=0.5)
                if self._stop:
                    return
                (req, received), self._pending = self._pending, None
            try:
                self._answer(req, received)
            except Exception as e:  # noqa: BLE001 - a failed decode is logged; the node keeps serving
                self.get_logger().error(f"plan request {req.request_id}: decoding failed: {e!r}")

    def observation(self, instruction: str) -> tuple[Observation | None, str]:
        """The latest observation, or None and what is missing."""
        js = self._joint_state
        if js is None:
            return None, "no /joint_states received yet"
        try:
            state = joint_positions(js, self.profile.joint_names)
        except ConversionError as e:
            return None, f"joint state unusable: {e}"
        images = {}
        for cam in self.params["cameras"]:
            img = self._images.get(cam)
            if img is None:
                return None, f"no image from /camera/{cam}/image_raw yet"
            try:
                images[cam] = image_to_rgb(img)
            except ConversionError as e:
                return None, f"image from {cam} unusable: {e}"
        stamp = seconds_from_stamp(js.header.stamp) or self._joint_state_recv
        return Observation(images=images, state=state, instruction=instruction, stamp_s=stamp,
                           gripper_closed=self.commanded_gripper()), ""

    def commanded_gripper(self) -> np.ndarray | None:
        """Closed flags of the last command's grippers; None (the measured widths decide) before any command or
        when the command is unusable."""
        cmd = self._command
        if cmd is None:
            return None
        try:
            widths = joint_positions(cmd, self.profile.joint_names)[self.profile.n_config :]
        except ConversionError as e:
            self.get_logger().warning(f"command on {self.params['command_topic']} unusable ({e}); the measured "
                                      "widths decide the gripper state", throttle_duration_sec=30.0)
            return None
        return self.profile.gripper_closed(widths)

    def _answer(self, req: PlanRequest, received: float) -> None:
        instruction = req.instruction or self.instruction
        obs, missing = self.observation(instruction)
        start = time.time()
        t0 = time.perf_counter()
        if obs is None:
            # Nothing to plan from: answer with an empty plan so the requester knows and asks again.
            self.get_logger().warning(f"plan request {req.request_id}: {missing}; answering with an empty plan",
                                      throttle_duration_sec=5.0)
            plan, stamp = Plan(waypoints=[], ends=False, decoder=self.params["decoder"]), start
        else:
            plan, stamp = self.planner.plan(obs, instruction, decoder=self.params["decoder"]), obs.stamp_s
        end = time.time()
        injected = self.delay.sleep_after(time.perf_counter() - t0)
        if callable(self.on_plan_decoded):
            self.on_plan_decoded(int(req.request_id), plan, obs)
        msg = plan_to_msg(plan, req.request_id, self.profile.config_names, self.profile.gripper_names, stamp,
                          received, start, end, injected)
        self.plan_pub.publish(msg)
        self.plans_sent += 1
        self.get_logger().debug(f"plan {req.request_id}: {len(plan.waypoints)} waypoints, ends={plan.ends}, "
                                f"{plan.backbone_passes} passes, {1000 * (end - start):.0f} ms (+{injected:.0f} ms)")

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._lock.notify()
        self._worker.join(timeout=2.0)


def main() -> None:
    main_fast(PlannerNode)
