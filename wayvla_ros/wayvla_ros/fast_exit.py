"""Node entry points that end fast: after rclpy has shut down, skip the interpreter teardown.

Tearing down a process that imported torch takes ~2.5 s on our machines (measured), which makes a
clean SIGINT stop look hung. Once `run_node` has destroyed the nodes and shut rclpy down nothing is
left to release, so the process exits at once with the node's code. An RCLError raised because the
signal handler shut the context down while the executor was building a wait set is a clean stop too.
`load_interruptibly` keeps a node that is stopped while its model loads from finishing the load first.
A node that seems stuck prints every thread's stack to its stderr on SIGUSR1 (`kill -USR1 PID`), and goes on.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import TypeVar

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from wayvla_ros.run import run_node

T = TypeVar("T")


def exit_after(run: Callable[[], int]) -> None:
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # where a stuck node is: kill -USR1 PID
    try:
        rc = run()
    except rclpy._rclpy_pybind11.RCLError:
        if rclpy.ok():
            raise
        rc = 0  # the context was shut down by SIGINT/SIGTERM mid-spin: a clean stop
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def load_interruptibly(load: Callable[[], T], context: Context) -> T:
    """Run `load` (e.g. importing torch and building a model: seconds) on a helper thread while the main
    thread watches `context`: a SIGINT/SIGTERM (rclpy's handlers shut the context down) raises
    ExternalShutdownException at once instead of after the load, so a node stopped while it is
    starting exits promptly (the process then ends, helper thread included)."""
    box: dict[str, object] = {}

    def target() -> None:
        try:
            box["value"] = load()
        except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
            box["error"] = e

    t = threading.Thread(target=target, name="load", daemon=True)
    t.start()
    while t.is_alive():
        t.join(0.05)
        if not context.ok():
            raise ExternalShutdownException()
    if "error" in box:
        raise box["error"]
    return box["value"]


def main_fast(make_node: Callable[[], Node]) -> None:
    exit_after(lambda: run_node(make_node))
