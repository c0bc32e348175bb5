"""30 Hz control-loop jitter with the whole stack running (sim bridge, planner, executor: the bundled policy),
beside a bare timer process at the same moment.

Jitter = |period - 33.3 ms| between consecutive executor ticks, from the ExecutorState stamps (taken at the
start of each tick, before any work). While the stack runs, a process with nothing but the same 30 Hz rclpy timer
publishes its own stamps on another topic: what the machine itself allows at that moment. Repeated runs; median /
p99 / max per run, then the median and spread over runs. Targets (issue 22): p99 <= 3 ms, max <= 10 ms.

``--compare`` adds runs of the executor with the expert on a thread of its own process (``expert_process:=false``,
the old layout) and of the worker-process layout without the priority change (``control_nice:=0``), interleaved.

    . bringup_scripts/env.sh && python bench/control_loop.py [--runs 3] [--seconds 20] [--mode overlap] [--compare]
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
from _node_stack import DEEP, Proc, domain, record_stack

from wayvla_msgs.msg import ExecutorState
from wayvla_ros.convert import seconds_from_stamp

BARE_TOPIC = "/bench/bare_timer"
BARE_TIMER = f"""
import rclpy, sys
from rclpy.executors import SingleThreadedExecutor
from wayvla_msgs.msg import ExecutorState
rclpy.init()
n = rclpy.create_node("bare_timer")
pub = n.create_publisher(ExecutorState, "{BARE_TOPIC}", 10)
def tick():
    m = ExecutorState(phase="moving")
    m.header.stamp = n.get_clock().now().to_msg()
    pub.publish(m)
n.create_timer(1 / 30, tick)
ex = SingleThreadedExecutor()  # the executor every node runs (wayvla_ros.run)
ex.add_node(n)
try:
    ex.spin()
except BaseException:
    pass
"""
VARIANTS = {"worker": {}, "thread": {"expert_process": False}, "worker_nice0": {"control_nice": 0}}


def jitter(stamps: list[float]) -> np.ndarray:
    return np.abs(np.diff(np.asarray(stamps)) - 1 / 30) * 1000


def stats(j: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(j)), float(np.percentile(j, 99)), float(j.max())


def run_once(node, env, logs: Path, tag: str, variant: str, a: argparse.Namespace) -> dict:
    ck = {"checkpoint": a.checkpoint} if a.checkpoint else {}
    bare: list[float] = []
    sub = node.create_subscription(ExecutorState, BARE_TOPIC, lambda m: bare.append(seconds_from_stamp(m.header.stamp)),
                                   DEEP)
    proc = subprocess.Popen([sys.executable, "-c", BARE_TIMER], env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        lis = record_stack(node, env, logs, tag, ck, {**ck, "replan_mode": a.mode, **VARIANTS[variant]}, a.seconds)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        node.destroy_subscription(sub)
    t = [s for s, _ in lis.states]
    window = [b for b in bare if t[0] <= b <= t[-1]]  # the bare timer's ticks of the same seconds (same clock)
    ex, bt = stats(jitter(t)), stats(jitter(window))
    moving = float(np.mean([m.phase == "moving" for _, m in lis.states]))
    print(f"run {tag} ({variant}): {len(t)} ticks, executor jitter median {ex[0]:.2f} ms, p99 {ex[1]:.2f} ms, "
          f"max {ex[2]:.2f} ms, moving {100 * moving:.0f}%; bare timer beside it: median {bt[0]:.2f} ms, "
          f"p99 {bt[1]:.2f} ms, max {bt[2]:.2f} ms ({len(window)} ticks)", flush=True)
    return {"executor": ex, "bare": bt, "moving": moving}


def summary(name: str, rows: list[dict], key: str) -> None:
    arr = np.array([r[key] for r in rows])
    med, p99, mx = np.median(arr, axis=0)
    runs = ", ".join(f"{v:.2f}" for v in arr[:, 1])
    print(f"{name}_jitter_median: {med:.3f} ms (runs: {', '.join(f'{v:.2f}' for v in arr[:, 0])})")
    print(f"{name}_jitter_max: {mx:.3f} ms (runs: {', '.join(f'{v:.2f}' for v in arr[:, 2])})")
    print(f"{name}_jitter_p99: {p99:.3f} ms (runs: {runs})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per run")
    ap.add_argument("--mode", default="overlap", choices=("wait", "overlap", "plan"))
    ap.add_argument("--checkpoint", default="", help="policy spec for planner and executor ('' = the bundled default)")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--compare", action="store_true", help="also the expert-on-a-thread and nice-0 layouts")
    a = ap.parse_args()
    logs = Path(tempfile.mkdtemp(prefix="bench_control_loop_"))
    variants = list(VARIANTS) if a.compare else ["worker"]
    res: dict[str, list[dict]] = {v: [] for v in variants}
    with domain() as (node, env):
        sim = Proc("wayvla_sim_bridge", "sim_bridge", {"image_size": a.image_size}, env, logs / "sim.log")
        try:
            for r in range(a.runs):
                for v in variants if r % 2 == 0 else variants[::-1]:
                    res[v].append(run_once(node, env, logs, f"{v}_{r}", v, a))
        finally:
            sim.stop()
    print(f"machine_load_average_1min: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores); logs in {logs}")
    for v in variants:
        if v != "worker":
            summary(f"control_loop_{v}", res[v], "executor")
    summary("bare_timer", res["worker"], "bare")
    print(f"control_loop_moving_fraction: {100 * float(np.median([r['moving'] for r in res['worker']])):.1f} %")
    summary("control_loop", res["worker"], "executor")  # headline last: p99 (target <= 3 ms, max <= 10 ms)


if __name__ == "__main__":
    main()
