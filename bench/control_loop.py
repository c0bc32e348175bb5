"""30 Hz control-loop jitter with the whole stack running (sim bridge, planner, executor, tiny model).

Jitter = |period - 33.3 ms| between consecutive executor ticks, from the ExecutorState stamps (taken at the
start of each tick, before any work). Repeated runs; median / p99 / max per run, then the median and
spread over runs. Target (issue 7): p99 <= 3 ms.

    . bringup_scripts/env.sh && python bench/control_loop.py [--runs 3] [--seconds 20] [--mode overlap]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from _node_stack import Listener, Proc, domain, record_stack


def run_once(node, env, logs: Path, tag: str, a: argparse.Namespace) -> tuple[tuple, float]:
    ck = {"checkpoint": a.checkpoint} if a.checkpoint else {}
    lis = record_stack(node, env, logs, tag, ck, {**ck, "replan_mode": a.mode}, a.seconds)
    t = np.array([s for s, _ in lis.states])
    jitter = np.abs(np.diff(t) - 1 / 30) * 1000
    stats = (float(np.median(jitter)), float(np.percentile(jitter, 99)), float(jitter.max()))
    moving = float(np.mean([m.phase == "moving" for _, m in lis.states]))
    print(f"run {tag}: {len(t)} ticks, jitter median {stats[0]:.2f} ms, "
          f"p99 {stats[1]:.2f} ms, max {stats[2]:.2f} ms, moving {100 * moving:.0f}%", flush=True)
    return stats, moving


BARE_TIMER = """
import rclpy, sys
from rclpy.executors import MultiThreadedExecutor
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from wayvla_msgs.msg import ExecutorState
rclpy.init()
n = rclpy.create_node("bare_timer")
pub = n.create_publisher(ExecutorState, "/wayvla/executor_state", 10)
def tick():
    m = ExecutorState(phase="moving")
    m.header.stamp = n.get_clock().now().to_msg()
    pub.publish(m)
n.create_timer(1 / 30, tick, callback_group=MutuallyExclusiveCallbackGroup())
ex = MultiThreadedExecutor(4)
ex.add_node(n)
try:
    ex.spin()
except BaseException:
    pass
"""


def bare_timer(node, env, seconds: float) -> tuple:
    """The same 30 Hz timer in a process that does nothing else: what the machine itself allows right now."""
    proc = subprocess.Popen([sys.executable, "-c", BARE_TIMER], env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lis = Listener(node)
    try:
        lis.spin(60, until=lambda: len(lis.states) > 5)
        lis.reset()
        lis.spin(seconds)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        lis.close()
    jitter = np.abs(np.diff([s for s, _ in lis.states]) - 1 / 30) * 1000
    stats = (float(np.median(jitter)), float(np.percentile(jitter, 99)), float(jitter.max()))
    print(f"bare timer: jitter median {stats[0]:.2f} ms, p99 {stats[1]:.2f} ms, max {stats[2]:.2f} ms", flush=True)
    return stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per run")
    ap.add_argument("--mode", default="overlap", choices=("wait", "overlap"))
    ap.add_argument("--checkpoint", default="", help="policy checkpoint ('' = bundled default, else tiny)")
    ap.add_argument("--image-size", type=int, default=224)
    a = ap.parse_args()
    logs = Path(tempfile.mkdtemp(prefix="bench_control_loop_"))
    res: list = []
    bare: list = []
    with domain() as (node, env):
        sim = Proc("wayvla_sim_bridge", "sim_bridge", {"image_size": a.image_size}, env, logs / "sim.log")
        try:
            for r in range(a.runs):
                res.append(run_once(node, env, logs, str(r), a))
                bare.append(bare_timer(node, env, a.seconds))
        finally:
            sim.stop()
    b = np.median(np.array(bare), axis=0)
    print(f"bare_timer_jitter_p99: {b[1]:.3f} ms (same machine, same moment, a process with only the timer)")
    print(f"bare_timer_jitter_max: {b[2]:.3f} ms")
    print(f"machine_load_average_1min: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores)")
    arr = np.array([s for s, _ in res])
    med, p99, mx = np.median(arr, axis=0)
    print(f"control_loop_jitter_median: {med:.3f} ms (runs: {', '.join(f'{v:.2f}' for v in arr[:, 0])})")
    print(f"control_loop_jitter_max: {mx:.3f} ms (runs: {', '.join(f'{v:.2f}' for v in arr[:, 2])})")
    print(f"control_loop_moving_fraction: {100 * float(np.median([m for _, m in res])):.1f} %")
    print(f"control_loop_jitter_p99: {p99:.3f} ms (runs: {', '.join(f'{v:.2f}' for v in arr[:, 1])}; target <= 3 ms)")

if __name__ == "__main__":
    main()
