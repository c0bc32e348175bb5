"""reset_task.py TASK SEED [--timeout S]: call /sim/reset and print the task's instruction (exit 1 on failure)."""

from __future__ import annotations

import argparse
import sys
import time

import rclpy

from wayvla_msgs.srv import ResetTask


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("task")
    ap.add_argument("seed", type=int)
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the sim bridge")
    a = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("reset_task")
    try:
        cli = node.create_client(ResetTask, "/sim/reset")
        if not cli.wait_for_service(timeout_sec=a.timeout):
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
