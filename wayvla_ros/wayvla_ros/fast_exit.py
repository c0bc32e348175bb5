"""Node entry points that end fast: after rclpy has shut down, skip the interpreter teardown.

Tearing down a process that imported torch takes ~2.5 s on our machines (measured), which makes a
clean SIGINT stop look hung. Once `run_node` has destroyed the nodes and shut rclpy down nothing is
left to release, so the process exits at once with the node's code. An RCLError raised because the
signal handler shut the context down while the executor was building a wait set is a clean stop too.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

import rclpy
from rclpy.node import Node

from wayvla_ros.run import run_node


def exit_after(run: Callable[[], int]) -> None:
    try:
        rc = run()
    except rclpy._rclpy_pybind11.RCLError:
        if rclpy.ok():
            raise
        rc = 0  # the context was shut down by SIGINT/SIGTERM mid-spin: a clean stop
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def main_fast(make_node: Callable[[], Node], num_threads: int = 4) -> None:
    exit_after(lambda: run_node(make_node, num_threads))
