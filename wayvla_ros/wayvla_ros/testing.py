"""Run wayvla nodes as real processes on a private DDS domain and watch the ROS graph: shared by the
integration tests (tests/) and the process benches (bench/). Run inside `. bringup_scripts/env.sh`."""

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
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node


def _checkout() -> Path:
    """The workspace checkout: this file's (the package is installed from source), else env.sh's WAYVLA_ROOT."""
    here = Path(__file__).resolve().parents[2]
    return here if (here / "bringup_scripts").is_dir() else Path(os.environ.get("WAYVLA_ROOT", here))


ROS2_RUN = _checkout() / "bringup_scripts" / "ros2_run.sh"


@contextlib.contextmanager
def ros_test_node(name: str = "wayvla_test") -> Iterator[tuple[Node, dict[str, str]]]:
    """A node on a domain id no other run holds; yields (node, env for child processes on that domain)."""
    with domain_coordinator.domain_id() as domain:
        context = Context()
        rclpy.init(context=context, domain_id=domain)
        node = rclpy.create_node(name, context=context)
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                   # env.sh's discovery range (the DDS profile decides it), localhost-only otherwise
                   ROS_AUTOMATIC_DISCOVERY_RANGE=os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"))
        try:
            yield node, env
        finally:
            node.destroy_node()
            rclpy.shutdown(context=context)


def ros_args(params: dict[str, object]) -> list[str]:
    """{name: value} -> `--ros-args -p name:=value ...` ([] for no parameters)."""
    return ["--ros-args"] + [x for k, v in params.items() for x in ("-p", f"{k}:={v}")] if params else []


class NodeProcess:
    """A node executable started through bringup_scripts/ros2_run.sh as a real process (own session), its
    stdout and stderr in `log`."""

    def __init__(self, package: str, executable: str, args: list[str], env: dict[str, str], log: Path) -> None:
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen([str(ROS2_RUN), package, executable, *args], env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> tuple[int, float]:
        """Send `sig`, wait (SIGKILL to its process group after `timeout` s); returns (exit code, seconds to exit)."""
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

    def dump_stacks(self, wait: float = 1.0) -> str:
        """Every thread's stack of the running node (its SIGUSR1 handler, `fast_exit.exit_after`), read from the
        end of its log: for the message of a test that finds a node stuck."""
        if self.proc.poll() is not None:
            return f"(exited with {self.proc.returncode})"
        n = len(self.output())
        self.proc.send_signal(signal.SIGUSR1)
        time.sleep(wait)
        return self.output()[n:]

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        if not self._log.closed:
            self._log.close()


def spin_until(node: Node, predicate: Callable[[], bool], timeout: float, step: float = 0.05) -> bool:
    """Spin `node` until `predicate()` holds or `timeout` s pass."""
    executor = SingleThreadedExecutor(context=node.context)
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
