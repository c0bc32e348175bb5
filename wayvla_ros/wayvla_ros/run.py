"""Run a node until SIGINT/SIGTERM and exit 0; a bad parameter exits 2 with its message."""

from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from wayvla_ros.params import ParameterError


def run_node(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    # rclpy's own handlers (C level, so they wake a blocked wait set) turn SIGINT and SIGTERM
    # into a context shutdown; a Python-level handler would only run once the main thread
    # returned to Python, which a node with nothing to do may never do.
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=SignalHandlerOptions.ALL)
    try:
        node = make_node()
    except ParameterError as e:
        print(f"[FATAL] {e}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        rclpy.try_shutdown()  # stopped while starting up: that is a clean stop too
        return 0
    except Exception:
        if not rclpy.ok():  # the context was shut down under a node still being built
            return 0
        raise
    # One thread: every callback only stores or converts a message (decoding and the expert run on threads or
    # processes of their own). rclpy's MultiThreadedExecutor busy-waits while a mutually exclusive group is taken:
    # a node with 100 Hz joint states and three cameras cost 79-95 % of a core that way (and dropped messages), the
    # single-threaded one 11-16 % (bench/node_executor.py).
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as e:
        if rclpy.ok():
            raise
        # The signal handler shut the context down while the executor was building a wait set or a
        # callback was publishing (an RCLError, an InvalidHandle): that is the stop we were asked for.
        print(f"[INFO] stopped while spinning ({type(e).__name__}: {e})", file=sys.stderr, flush=True)
    finally:
        close = getattr(node, "close", None)
        if callable(close):
            close()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main_for(make_node: Callable[[], Node]) -> None:
    sys.exit(run_node(make_node))
