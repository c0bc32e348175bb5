"""reset_task.py TASK SEED [--timeout S] [--watch NAME=PID ...]: call /sim/reset and print the task's instruction
(exit 1 on failure). A watched process that is gone while waiting (a node that failed to start) ends the wait at
once, naming it."""

from __future__ import annotations

import argparse
import sys
import time

import rclpy

from wayvla_msgs.srv import ResetTask
from wayvla_ros.processes import running


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("task")
    ap.add_argument("seed", type=int)
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the sim bridge")
    ap.add_argument("--watch", nargs="*", default=[], metavar="NAME=PID",
                    help="processes of the stack: stop waiting when one is gone")
    a = ap.parse_args()
    watched = [(w.split("=", 1)[0], int(w.split("=", 1)[1])) for w in a.watch]
    rclpy.init()
    node = rclpy.create_node("reset_task")
    try:
        cli = node.create_client(ResetTask, "/sim/reset")
        t0 = time.monotonic()
        while not cli.wait_for_service(timeout_sec=0.5):
            gone = [f"{name} (pid {pid})" for name, pid in watched if not running(pid)]
            if gone:
                print(f"reset_task: {', '.join(gone)} exited before /sim/reset was up; see its log", file=sys.stderr)
                return 1
            if time.monotonic() - t0 > a.timeout:
                print(f"reset_task: /sim/reset did not appear within {a.timeout:.0f} s", file=sys.stderr)
                return 1
        fut = cli.call_async(ResetTask.Request(task=a.task, seed=a.seed))
        deadline = time.monotonic() + a.timeout
        while not fut.done() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        res = fut.result()
        if res is None or not res.success:
            print(f"reset_task: reset to {a.task}/{a.seed} failed: {res.message if res else 'no answer'}",
                  file=sys.stderr)
            return 1
        print(f"task {a.task} seed {a.seed}: {res.instruction!r}")
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
