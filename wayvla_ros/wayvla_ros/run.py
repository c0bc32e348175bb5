"""Run a node until SIGINT/SIGTERM and exit 0; a bad parameter exits 2 with its message."""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node

from wayvla_ros.params import ParameterError


def run_node(make_node: Callable[[], Node], num_threads: int = 4, args: list[str] | None = None) -> int:
    rclpy.init(args=args if args is not None else sys.argv)
    # SIGTERM is turned into the same clean shutdown as SIGINT.
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    node = None
    try:
        node = make_node()
    except ParameterError as e:
        print(f"[FATAL] {e}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 2
    executor = MultiThreadedExecutor(num_threads=num_threads)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        close = getattr(node, "close", None)
        if callable(close):
            close()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main_for(make_node: Callable[[], Node], num_threads: int = 4) -> None:
    sys.exit(run_node(make_node, num_threads))
