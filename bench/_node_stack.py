"""Shared by bench/control_loop.py and bench/duty_cycle.py: start nodes as processes on a private
domain and record what the executor says (run inside `. bringup_scripts/env.sh`)."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from wayvla_msgs.msg import ExecutorState, PlanRequest, WaypointPlan
from wayvla_ros.convert import seconds_from_stamp
from wayvla_ros.testing import NodeProcess, ros_args, ros_test_node

DEEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def domain() -> contextlib.AbstractContextManager[tuple[Node, dict[str, str]]]:
    """A bench node on a private domain; yields (node, env for the node processes)."""
    return ros_test_node("bench")


class Proc(NodeProcess):
    """A node process started with {name: value} parameters."""

    def __init__(self, package: str, exe: str, params: dict[str, object], env: dict[str, str], log: Path) -> None:
        super().__init__(package, exe, ros_args(params), env, log)


class Listener:
    """ExecutorState (with its tick stamps), requests and plans."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.states: list[tuple[float, ExecutorState]] = []  # (tick stamp s, msg)
        self.requests: dict[int, float] = {}  # request id -> sent stamp s
        self.plans: dict[int, WaypointPlan] = {}
        self.subs = [
            node.create_subscription(ExecutorState, "/wayvla/executor_state",
                                     lambda m: self.states.append((seconds_from_stamp(m.header.stamp), m)), DEEP),
            node.create_subscription(PlanRequest, "/wayvla/plan_request",
                                     self._on_request, DEEP),
            node.create_subscription(WaypointPlan, "/wayvla/plan", lambda m: self.plans.__setitem__(m.request_id, m),
                                     DEEP),
        ]
        self.exe = SingleThreadedExecutor(context=node.context)
        self.exe.add_node(node)

    def _on_request(self, m: PlanRequest) -> None:
        self.requests[m.request_id] = seconds_from_stamp(m.header.stamp)

    def moving(self) -> bool:
        return any(m.phase == "moving" for _, m in self.states)

    def spin(self, seconds: float, until=None) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until is not None and until():
                return True
            self.exe.spin_once(timeout_sec=0.05)
        return until() if until is not None else True

    def reset(self) -> None:
        self.states.clear()
        self.requests.clear()
        self.plans.clear()

    def close(self) -> None:
        for s in self.subs:
            self.node.destroy_subscription(s)
        self.exe.remove_node(self.node)


def record_stack(node: Node, env: dict[str, str], logs: Path, tag: str, planner: dict[str, object],
                 executor: dict[str, object], seconds: float) -> Listener:
    """Start a planner and an executor (parameters `planner`, `executor`; logs `logs/<node>_<tag>.log`), wait
    until the executor moves, then record `seconds` of the running stack. Returns the closed Listener."""
    procs = [Proc("wayvla_planner_node", "planner", planner, env, logs / f"planner_{tag}.log"),
             Proc("wayvla_executor_node", "executor", executor, env, logs / f"executor_{tag}.log")]
    lis = Listener(node)
    try:
        if not lis.spin(120, until=lis.moving):
            raise SystemExit(f"{tag}: the stack did not start moving; logs in {logs}")
        lis.reset()
        lis.spin(seconds)
    finally:
        for p in procs:
            p.stop()
        lis.close()
    return lis
