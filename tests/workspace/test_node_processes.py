"""Every node executable starts as a real process, shows up on the ROS graph with its topics,
receives a message, and shuts down cleanly on SIGINT; bad parameters end it with a clear message."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from tests.support.ros_helpers import ROS2_RUN, NodeProcess, node_names, ros_test_node, spin_until, topic_names
from wayvla_msgs.msg import PlanRequest, WaypointPlan

NODES = [
    # package, executable, node name, topics it must create
    ("wayvla_planner_node", "planner", "planner", {"/wayvla/plan", "/wayvla/plan_request", "/joint_states"}),
    ("wayvla_executor_node", "executor", "executor",
     {"/wayvla/joint_command", "/wayvla/plan", "/wayvla/executor_state", "/wayvla/plan_request"}),
    ("wayvla_sim_bridge", "sim_bridge", "sim_bridge", {"/joint_states", "/camera/external/image_raw",
                                                       "/wayvla/joint_command"}),
    ("wayvla_telemetry", "recorder", "recorder", set()),
]


@contextlib.contextmanager
def _started(tmp_path: Path, package: str, executable: str, name: str) -> Iterator[tuple[Node, NodeProcess]]:
    """The node's executable as a process on a private domain, once `name` shows on the graph; killed on exit."""
    args = ["--ros-args", "-p", f"output:={tmp_path / 'bag'}"] if executable == "recorder" else []
    with ros_test_node() as (node, env):
        proc = NodeProcess(package, executable, args, env, tmp_path / "node.log")
        try:
            assert spin_until(node, lambda: name in node_names(node), timeout=60), proc.output()
            yield node, proc
        finally:
            proc.kill()


@pytest.mark.integration
@pytest.mark.parametrize(("package", "executable", "name", "topics"), NODES, ids=[n[1] for n in NODES])
def test_node_starts_serves_and_stops(tmp_path: Path, package: str, executable: str, name: str,
                                      topics: set[str]) -> None:
    with _started(tmp_path, package, executable, name) as (node, proc):
        # the planner and executor create their topics after their warm-up, which exports the bundle's ONNX graphs
        # the first time (5-17 s each here; one CI run beside other tests took over 20 s)
        assert spin_until(node, lambda: topics <= topic_names(node), timeout=180), (
            f"missing topics {topics - topic_names(node)}\n{proc.output()}")
        assert _delivers_a_message(node, executable), proc.output()
        time.sleep(0.5)
        rc, seconds = proc.stop()
    assert rc == 0, proc.output()
    assert seconds < 2.0, f"shutdown took {seconds:.2f} s"


def _delivers_a_message(node, executable: str) -> bool:
    """Send the node a message of the right type and observe its effect on the graph or its outputs."""
    if executable == "planner":
        # A plan request is answered with a plan carrying the same request id.
        plans: list[WaypointPlan] = []
        node.create_subscription(WaypointPlan, "/wayvla/plan", plans.append, 10)
        pub = node.create_publisher(PlanRequest, "/wayvla/plan_request", 10)
        for _ in range(60):  # the planner may still be loading its model: ask again each second
            pub.publish(PlanRequest(request_id=42))
            if spin_until(node, lambda: any(p.request_id == 42 for p in plans), timeout=1.0):
                return True
        return False
    if executable == "recorder":
        # The recorder subscribes to a topic that appears after it started.
        pub = node.create_publisher(String, "/foundation_probe", 10)
        return spin_until(node, lambda: pub.publish(String(data="x")) or
                          node.count_subscribers("/foundation_probe") > 0, timeout=20)
    # Executor and sim bridge subscribe to joint data: a matched subscription is the evidence.
    topic = "/joint_states" if executable == "executor" else "/wayvla/joint_command"
    pub = node.create_publisher(JointState, topic, 10)
    return spin_until(node, lambda: pub.get_subscription_count() > 0, timeout=20)


@pytest.mark.parametrize(("package", "executable", "param", "value"), [
    ("wayvla_planner_node", "planner", "decoder", "fast_ar"),
    ("wayvla_planner_node", "planner", "temperature", "hot"),
    ("wayvla_planner_node", "planner", "value_bins", "mean"),
    ("wayvla_executor_node", "executor", "control_rate_hz", "-5.0"),
    ("wayvla_executor_node", "executor", "replan_mode", "later"),
    ("wayvla_sim_bridge", "sim_bridge", "real_time_factor", "0.0"),
])
def test_bad_parameter_exits_nonzero_naming_it(package: str, executable: str, param: str, value: str) -> None:
    out = subprocess.run([str(ROS2_RUN), package, executable, "--ros-args", "-p", f"{param}:={value}"],
                         capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert out.returncode != 0
    assert param in (out.stdout + out.stderr)


@pytest.mark.integration
@pytest.mark.parametrize(("package", "executable", "name", "topics"), NODES, ids=[n[1] for n in NODES])
def test_node_exits_cleanly_on_sigterm(tmp_path: Path, package: str, executable: str, name: str,
                                       topics: set[str]) -> None:
    with _started(tmp_path, package, executable, name) as (_, proc):
        time.sleep(1.0)  # idle: nothing but the wait set keeps the node's main thread busy
        rc, seconds = proc.stop(signal.SIGTERM)
    assert rc == 0, proc.output()
    assert seconds < 2.0, f"shutdown took {seconds:.2f} s"


@pytest.mark.integration
@pytest.mark.parametrize(("package", "executable", "args"), [
    ("wayvla_planner_node", "planner", ["planner_compile:=onnx"]),
    # an in-process expert (no worker) exports in the node's own warm-up
    ("wayvla_executor_node", "executor", ["expert_compile:=onnx", "expert_process:=false"]),
], ids=["planner", "executor"])
def test_a_node_stopped_while_it_exports_its_graphs_exits_at_once(tmp_path: Path, package: str, executable: str,
                                                                   args: list[str]) -> None:
    ros_args = ["--ros-args", "-p", "checkpoint:=random:small"] + [a for kv in args for a in ("-p", kv)]
    with ros_test_node() as (node, env):
        # no export cache: an earlier test's export of these weights would end the warm-up before the stop
        proc = NodeProcess(package, executable, ros_args, dict(env, WAYVLA_ONNX_CACHE="off"), tmp_path / "node.log")
        try:  # stopped once the warm-up call that exports has begun
            assert spin_until(node, lambda: "a warm-up" in proc.output(), timeout=60), proc.output()
            time.sleep(0.5)
            rc, seconds = proc.stop(signal.SIGTERM)
        finally:
            proc.kill()
    log = proc.output()
    assert "ONNX Runtime for" not in log, log  # stopped before the export ended: the test can fail
    assert rc == 0, log
    assert seconds < 2.0, f"shutdown took {seconds:.2f} s"


@pytest.mark.integration
def test_sigusr1_prints_every_thread_and_the_node_goes_on(tmp_path: Path) -> None:
    """A node that seems stuck is asked where it is (`kill -USR1 PID`): its threads' stacks go to its log, and
    it keeps serving."""
    with _started(tmp_path, "wayvla_planner_node", "planner", "planner") as (node, proc):
        assert _delivers_a_message(node, "planner"), proc.output()
        stacks = proc.dump_stacks()
        assert "most recent call first" in stacks and stacks.lower().count("thread 0x") >= 2, stacks[-2000:]
        assert "spin" in stacks  # the main thread is in the executor's spin
        assert _delivers_a_message(node, "planner"), proc.output()
        rc, _ = proc.stop()
    assert rc == 0, proc.output()
