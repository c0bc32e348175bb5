"""Helpers for the node integration tests: processes, topic recorders, the command-limits check."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from tests.support.fakes import LIMITS
from tests.support.ros_helpers import ROOT, NodeProcess, spin_until
from wayvla_msgs.msg import ExecutorState, PlanRejection, PlanRequest, WaypointPlan
from wayvla_ros.convert import seconds_from_stamp
from wayvla_ros.qos import RELIABLE, SENSOR

STANDIN = "checkpoint:=python:wayvla_ros.standin_policy:make"
DEEP = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
DT = 1 / 30


def child_env(env: dict[str, str]) -> dict[str, str]:
    return dict(env, PYTHONPATH=f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}")


class ScriptProcess(NodeProcess):
    """A python script (e.g. the fake sim) as a process, with NodeProcess's stop/kill/output."""

    def __init__(self, script: Path, args: list[str], env: dict[str, str], log: Path) -> None:
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen([sys.executable, str(script), *args], env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)


def node(package: str, exe: str, params: list[str], env: dict[str, str], log: Path,
         debug_loggers: tuple[str, ...] = ()) -> NodeProcess:
    """``debug_loggers``: loggers (node names) whose debug lines go to the log too."""
    levels = [x for name in debug_loggers for x in ("--log-level", f"{name}:=debug")]
    args = ["--ros-args", *[x for p in params for x in ("-p", p)], *levels] if params or levels else []
    return NodeProcess(package, exe, args, child_env(env), log)


def fake_sim(env: dict[str, str], log: Path, static: bool = False) -> ScriptProcess:
    script = ROOT / "tests" / "support" / "fake_sim.py"
    return ScriptProcess(script, ["--static"] if static else [], child_env(env), log)


class Recorder:
    """Everything the executor and planner say, with receive times; checks every command against the limits."""

    def __init__(self, n: Node) -> None:
        self.node = n
        self.states: list[tuple[float, ExecutorState]] = []
        self.commands: list[tuple[float, np.ndarray]] = []
        self.command_stamps: list[tuple[float, np.ndarray]] = []  # (header stamp s, command)
        self.requests: list[tuple[float, PlanRequest]] = []
        self.plans: list[tuple[float, WaypointPlan]] = []
        self.rejections: list[PlanRejection] = []
        self.joint_states: list[tuple[float, np.ndarray]] = []
        self.violations: list[str] = []
        self.joint_state_stamps: list[float] = []  # header stamps (sender clock)
        def stamped(box: list):
            return lambda m: box.append((time.monotonic(), m))

        n.create_subscription(ExecutorState, "/wayvla/executor_state", stamped(self.states), RELIABLE)
        # deep queue: a command dropped by a slow test subscriber would look like a jump between two others
        n.create_subscription(JointState, "/wayvla/joint_command", self._on_command, DEEP)
        n.create_subscription(PlanRequest, "/wayvla/plan_request", stamped(self.requests), RELIABLE)
        n.create_subscription(WaypointPlan, "/wayvla/plan", stamped(self.plans), RELIABLE)
        n.create_subscription(PlanRejection, "/wayvla/plan_rejected", self.rejections.append, DEEP)
        n.create_subscription(JointState, "/joint_states", self._on_joint_state, SENSOR)

    def _on_joint_state(self, msg: JointState) -> None:
        self.joint_states.append((time.monotonic(), np.asarray(msg.position)))
        self.joint_state_stamps.append(seconds_from_stamp(msg.header.stamp))

    def _on_command(self, msg: JointState) -> None:
        q = np.asarray(msg.position, dtype=np.float64)
        if q.shape != (16,) or not np.all(np.isfinite(q)):
            self.violations.append(f"malformed command {q}")
        elif np.any(q < LIMITS.position_lo - 1e-9) or np.any(q > LIMITS.position_hi + 1e-9):
            self.violations.append(f"command beyond position limits {q}")
        elif self.commands:
            # one tick's velocity limit per control period between the two commands' own tick stamps
            stamp, (prev_stamp, prev_q) = seconds_from_stamp(msg.header.stamp), self.command_stamps[-1]
            ticks = max(1, round((stamp - prev_stamp) / DT)) if stamp and prev_stamp else 1
            step = np.abs(q - prev_q)
            if np.any(step > LIMITS.velocity * DT * ticks * 1.01 + 1e-9):
                self.violations.append(f"command step beyond the velocity limit {step.max()} over {ticks} tick(s)")
        self.commands.append((time.monotonic(), q))
        self.command_stamps.append((seconds_from_stamp(msg.header.stamp), q))

    def spin(self, seconds: float) -> None:
        spin_until(self.node, lambda: False, timeout=seconds)

    def wait_for(self, predicate, timeout: float) -> bool:
        return spin_until(self.node, predicate, timeout=timeout)

    def phases(self, since: float = 0.0) -> list[str]:
        return [m.phase for t, m in self.states if t >= since]

    def unheard(self) -> list[str]:
        """The stack's topics this subscriber has had nothing on yet. Moving arms prove that the nodes found each
        other, not that this test node found each of them: on a loaded machine one DDS participant's discovery can
        lag the others' by seconds, and a test reading a topic before it is matched sees it empty."""
        boxes = {"/wayvla/executor_state": self.states, "/wayvla/joint_command": self.commands,
                 "/wayvla/plan_request": self.requests, "/wayvla/plan": self.plans, "/joint_states": self.joint_states}
        return [topic for topic, box in boxes.items() if not box]

    def wait_heard_all(self, timeout: float) -> list[str]:
        """Spin until every topic of `unheard` has had a message; returns those still silent (empty: all heard)."""
        self.wait_for(lambda: not self.unheard(), timeout=timeout)
        return self.unheard()


def call_set_bool(rec: Recorder, name: str, value: bool) -> None:
    cli = rec.node.create_client(SetBool, name)
    assert cli.wait_for_service(timeout_sec=20), f"{name} not available"
    fut = cli.call_async(SetBool.Request(data=value))
    assert rec.wait_for(fut.done, timeout=10) and fut.result().success


def stop_all(procs: list[NodeProcess]) -> None:
    for p in reversed(procs):
        try:
            p.stop(signal.SIGINT, timeout=5.0)
        finally:
            p.kill()
