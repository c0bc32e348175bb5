"""Helpers for rclpy integration tests: a private DDS domain, node processes, graph waits."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import domain_coordinator
import rclpy
from rclpy.context import Context
from rclpy.node import Node

ROOT = Path(__file__).resolve().parents[1]
ROS2_RUN = ROOT / "bringup_scripts" / "ros2_run.sh"


@contextlib.contextmanager
def ros_test_node(name: str = "wayvla_test") -> Iterator[tuple[Node, dict[str, str]]]:
    """A test node on a domain id no other test run holds; yields (node, env for child processes)."""
    with domain_coordinator.domain_id() as domain:
        context = Context()
        rclpy.init(context=context, domain_id=domain)
        node = rclpy.create_node(name, context=context)
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        try:
            yield node, env
        finally:
            node.destroy_node()
            rclpy.shutdown(context=context)


class NodeProcess:
    """A node executable started through bringup_scripts/ros2_run.sh as a real process."""

    def __init__(self, package: str, executable: str, args: list[str], env: dict[str, str], log: Path) -> None:
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen([str(ROS2_RUN), package, executable, *args], env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> tuple[int, float]:
        """Send `sig`, wait; returns (exit code, seconds to exit)."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            rc = self.proc.wait()
        self._log.close()
        return rc, time.monotonic() - t0

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        if not self._log.closed:
            self._log.close()


def spin_until(node: Node, predicate: Callable[[], bool], timeout: float, step: float = 0.05) -> bool:
    """Spin `node` until `predicate()` holds or `timeout` s pass."""
    executor = rclpy.executors.SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            executor.spin_once(timeout_sec=step)
        return predicate()
    finally:
        executor.remove_node(node)


def node_names(node: Node) -> set[str]:
    return {n for n, _ in node.get_node_names_and_namespaces()}


def topic_names(node: Node) -> set[str]:
    return {t for t, _ in node.get_topic_names_and_types()}
