"""The sim bridge as a real process over DDS: reset, joint states following streamed commands, camera
images, rejection and counting of malformed commands, clamping at the joint limits, clean SIGINT.

Counters are read from `/sim/task_status`'s `message` (`key=value` pairs, see wayvla_sim_bridge.node).
One bridge process serves the whole module (start-up dominates); the SIGINT test runs last.
"""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String

from tests.support.ros_helpers import NodeProcess, ros_test_node, spin_until
from wayvla_core.robots import dual_ar5_5 as robot
from wayvla_msgs.srv import ResetTask, TaskStatus
from wayvla_ros.convert import image_to_rgb, joint_positions, joint_state_msg
from wayvla_ros.qos import LATCHED, RELIABLE, SENSOR

pytestmark = pytest.mark.integration

NAMES = list(robot.ALL_JOINT_NAMES)
CAMERAS = ("external", "left_wrist", "right_wrist")
IMAGE_SIZE = 96


class Probe:
    """Test-side subscriptions and clients: what the bridge publishes, timestamped on arrival."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.joint_states: list[tuple[float, JointState]] = []
        self.images: dict[str, list[tuple[float, Image]]] = {c: [] for c in CAMERAS}
        node.create_subscription(JointState, "/joint_states", lambda m: self.joint_states.append((time.monotonic(), m)),
                                 SENSOR)
        for c in CAMERAS:
            node.create_subscription(Image, f"/camera/{c}/image_raw",
                                     lambda m, c=c: self.images[c].append((time.monotonic(), m)), SENSOR)
        self.command_pub = node.create_publisher(JointState, "/wayvla/joint_command", RELIABLE)
        self.reset_client = node.create_client(ResetTask, "/sim/reset")
        self.status_client = node.create_client(TaskStatus, "/sim/task_status")
        self.sent = 0  # commands published by stream()

    def spin(self, seconds: float) -> None:
        spin_until(self.node, lambda: False, timeout=seconds)

    def call(self, client, request, timeout: float = 10.0):  # noqa: ANN001, ANN201
        assert client.wait_for_service(timeout_sec=timeout), f"service {client.srv_name} not available"
        future = client.call_async(request)
        assert spin_until(self.node, future.done, timeout=timeout), f"{client.srv_name} did not answer"
        return future.result()

    def status(self) -> tuple[TaskStatus.Response, dict[str, float]]:
        r = self.call(self.status_client, TaskStatus.Request())
        return r, {k: float(v) for k, v in (kv.split("=") for kv in r.message.split())}

    def reset(self, task: str, seed: int) -> ResetTask.Response:
        return self.call(self.reset_client, ResetTask.Request(task=task, seed=seed))

    def counters_once(self, key: str, base: dict[str, float], want: float, timeout: float = 10.0) -> dict[str, float]:
        """Counters once `key` has grown by `want` since `base`, or at `timeout`: reliable QoS delivers every
        command, though a loaded machine may take a while to hand over the last ones."""
        deadline = time.monotonic() + timeout
        while True:
            self.spin(0.2)
            _, counters = self.status()
            if counters[key] - base[key] >= want or time.monotonic() > deadline:
                return counters

    def latest_q(self) -> np.ndarray:
        return joint_positions(self.joint_states[-1][1], NAMES)

    def stream(self, msg_for_tick, seconds: float, hz: float = 30.0) -> None:  # noqa: ANN001
        """Publish msg_for_tick() at `hz` for `seconds` while spinning."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.command_pub.publish(msg_for_tick())
            self.sent += 1
            self.spin(1.0 / hz)


@pytest.fixture(scope="module")
def bridge(tmp_path_factory: pytest.TempPathFactory):
    log = Path(tmp_path_factory.mktemp("bridge")) / "sim_bridge.log"
    with ros_test_node("bridge_probe") as (node, env):
        proc = NodeProcess("wayvla_sim_bridge", "sim_bridge",
                           ["--ros-args", "-p", "task:=pepper_swap", "-p", "seed:=1000",
                            "-p", f"image_size:={IMAGE_SIZE}"], env, log)
        probe = Probe(node)
        try:
            assert spin_until(node, lambda: len(probe.joint_states) > 10, timeout=60), proc.output()
            yield probe, proc
        finally:
            proc.kill()


def test_reset_publishes_instruction_and_status(bridge: tuple[Probe, NodeProcess]) -> None:
    probe, proc = bridge
    r = probe.reset("pepper_banana", 1001)
    assert r.success, r.message
    assert r.instruction.strip()
    # A subscriber that joins after the reset still gets the instruction (latched).
    got: list[str] = []
    probe.node.create_subscription(String, "/wayvla/instruction", lambda m: got.append(m.data), LATCHED)
    assert spin_until(probe.node, lambda: got, timeout=10), proc.output()
    assert got[-1] == r.instruction
    probe.spin(0.5)
    status, _ = probe.status()
    assert (status.task, status.seed) == ("pepper_banana", 1001)
    assert status.step_budget > 0 and not status.success
    assert 0.0 < status.sim_time < 30.0 and status.steps == int(status.sim_time * 30 + 1e-6)
    bad = probe.reset("no_such_task", 1)
    assert not bad.success and "no_such_task" in bad.message and "pepper_swap" in bad.message
    assert probe.status()[0].task == "pepper_banana"  # a failed reset leaves the scene as it was


def test_joint_states_follow_streamed_commands(bridge: tuple[Probe, NodeProcess]) -> None:
    probe, proc = bridge
    assert probe.reset("pepper_swap", 1002).success
    probe.spin(0.5)
    _, before = probe.status()
    sent0 = probe.sent
    q0 = probe.latest_q()
    target = {"left_joint_1": q0[0] + 0.3, "right_joint_4": q0[10] - 0.25, "right_gripper": 0.03}
    # A subset of the joints, by name, in an order unlike /joint_states'.
    probe.stream(lambda: joint_state_msg(list(target), np.array(list(target.values()))), seconds=2.5)
    t_cut = time.monotonic() - 1.0
    recent = [m for t, m in probe.joint_states if t > t_cut]
    # 100 Hz on an idle machine (bench/sim_bridge.py); a shared, overloaded one delivers fewer.
    assert len(recent) >= 40, f"{len(recent)} joint states in the last second (want 100 Hz)\n{proc.output()}"
    last = recent[-1]
    assert list(last.name) == NAMES and len(last.velocity) == 16
    q = joint_positions(last, NAMES)
    for name, value in target.items():
        tol = 0.004 if name.endswith("gripper") else 0.03
        assert abs(q[NAMES.index(name)] - value) < tol, f"{name}: {q[NAMES.index(name)]:.4f} != {value:.4f}"
    others = [i for i, n in enumerate(NAMES) if n not in target and not n.endswith("gripper")]
    assert np.max(np.abs(q[others] - q0[others])) < 0.03, "uncommanded joints must keep their targets"
    assert np.max(np.abs(joint_positions(recent[-1], NAMES)[:14] - joint_positions(recent[-10], NAMES)[:14])) < 0.01
    counters = probe.counters_once("commands_accepted", before, probe.sent - sent0)
    assert counters["commands_accepted"] - before["commands_accepted"] == probe.sent - sent0 > 30
    assert counters["commands_rejected"] == 0 and counters["targets_clamped"] == 0


def test_images_have_declared_encoding_size_and_rate(bridge: tuple[Probe, NodeProcess]) -> None:
    probe, proc = bridge
    t0 = time.monotonic()
    probe.spin(2.0)
    for cam in CAMERAS:
        frames = [m for t, m in probe.images[cam] if t > t0]
        assert len(frames) >= 12, f"{cam}: {len(frames)} frames in 2 s (want 10 Hz)\n{proc.output()}"
        m = frames[-1]
        assert (m.encoding, m.height, m.width, m.step) == ("rgb8", IMAGE_SIZE, IMAGE_SIZE, 3 * IMAGE_SIZE)
        assert m.header.frame_id == f"{cam}_camera"
        rgb = image_to_rgb(m)
        assert rgb.shape == (IMAGE_SIZE, IMAGE_SIZE, 3) and rgb.std() > 5.0, f"{cam} image is blank"


def test_malformed_commands_are_rejected_counted_and_survived(bridge: tuple[Probe, NodeProcess]) -> None:
    probe, proc = bridge
    _, before = probe.status()
    q_before = probe.latest_q()
    bad = [
        JointState(name=["left_joint_1", "elbow_of_doom"], position=[0.1, 0.2]),  # unknown name
        JointState(name=["left_joint_1", "left_joint_2"], position=[0.1]),  # length mismatch
        JointState(name=["left_joint_3"], position=[math.nan]),  # non-finite
        JointState(name=["right_joint_2"], position=[math.inf]),
        JointState(name=["left_joint_1", "left_joint_1"], position=[0.1, 0.2]),  # repeated
        JointState(),  # empty
    ]
    for msg in bad:
        probe.command_pub.publish(msg)
        probe.spin(0.05)
    after = probe.counters_once("commands_rejected", before, len(bad))
    assert after["commands_rejected"] - before["commands_rejected"] == len(bad), proc.output()
    assert after["commands_accepted"] == before["commands_accepted"]
    assert np.max(np.abs(probe.latest_q()[:14] - q_before[:14])) < 0.02, "a rejected command moved the robot"
    # Beyond the limits: clamped (two targets), counted, and the joint stops at its limit.
    lo, hi = robot.all_position_limits()
    j = NAMES.index("left_joint_7")
    sent0 = probe.sent
    probe.stream(lambda: joint_state_msg(["left_joint_7", "left_gripper"], np.array([hi[j] + 1.0, 0.5])), seconds=1.5)
    clamped = probe.counters_once("targets_clamped", after, 2 * (probe.sent - sent0))
    assert clamped["targets_clamped"] - after["targets_clamped"] == 2 * (probe.sent - sent0)
    q = probe.latest_q()
    assert hi[j] - 0.05 < q[j] <= hi[j] + 0.01 and q[NAMES.index("left_gripper")] <= hi[14] + 0.002
    assert proc.proc.poll() is None, f"bridge died\n{proc.output()}"
    assert "rejected joint command" in proc.output()


def test_sigint_exits_zero_within_two_seconds(bridge: tuple[Probe, NodeProcess]) -> None:
    probe, proc = bridge
    rc, seconds = proc.stop(signal.SIGINT, timeout=10)
    log = proc.log_path.read_text(errors="replace")  # stop() closed the log handle
    assert rc == 0 and seconds < 2.0, f"exit {rc} after {seconds:.2f} s\n{log}"
    assert "Traceback" not in log, log


def test_sim_clock_real_time_factor_and_camera_subset(tmp_path: Path) -> None:
    """publish_clock: /clock and header stamps are simulated time; real_time_factor 0.5 runs at half speed;
    `cameras` picks the published cameras and `camera_rate_hz` their rate; SIGTERM ends it cleanly."""
    from rosgraph_msgs.msg import Clock

    with ros_test_node("bridge_clock_probe") as (node, env):
        proc = NodeProcess("wayvla_sim_bridge", "sim_bridge",
                           ["--ros-args", "-p", "publish_clock:=true", "-p", "real_time_factor:=0.5",
                            "-p", "cameras:=[external]", "-p", "camera_rate_hz:=5.0", "-p", "image_size:=32"],
                           env, tmp_path / "bridge.log")
        probe = Probe(node)
        clocks: list[tuple[float, float]] = []
        node.create_subscription(Clock, "/clock", lambda m: clocks.append(
            (time.monotonic(), m.clock.sec + m.clock.nanosec * 1e-9)), SENSOR)
        try:
            assert spin_until(node, lambda: len(clocks) > 10 and probe.images["external"], timeout=60), proc.output()
            t0 = time.monotonic()
            probe.spin(2.0)
            window = [(w, s) for w, s in clocks if w > t0]
            rtf = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])
            assert 0.3 < rtf < 0.56, f"real-time factor {rtf:.2f}, want 0.5"
            js = probe.joint_states[-1][1]
            assert abs(js.header.stamp.sec + js.header.stamp.nanosec * 1e-9 - clocks[-1][1]) < 0.5  # sim stamps
            frames = [m for t, m in probe.images["external"] if t > t0]
            assert 2 <= len(frames) <= 7, f"{len(frames)} frames in 2 s at 5 Hz x factor 0.5"
            assert frames[-1].width == 32
            assert not probe.images["left_wrist"] and not probe.images["right_wrist"]
            rc, seconds = proc.stop(signal.SIGTERM, timeout=10)  # what `kill`, systemd and docker send
            assert rc == 0 and seconds < 2.0, f"SIGTERM: exit {rc} after {seconds:.2f} s\n{proc.output()}"
        finally:
            proc.kill()


@pytest.mark.parametrize(("arg", "says"), [("cameras:=[top]", "cameras"), ("task:=stack_cups", "task")])
def test_bad_parameter_exits_2_naming_it(tmp_path: Path, arg: str, says: str) -> None:
    with ros_test_node("bridge_param_probe") as (_, env):
        proc = NodeProcess("wayvla_sim_bridge", "sim_bridge", ["--ros-args", "-p", arg], env, tmp_path / "b.log")
        try:
            rc = proc.proc.wait(timeout=60)
        finally:
            proc.kill()
        log = proc.log_path.read_text(errors="replace")
        assert rc == 2 and f"parameter '{says}'" in log, log
