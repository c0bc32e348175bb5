"""What a node's spin costs under the sim bridge's sensor streams, by rclpy executor: the planner's subscription
set (three 224 px cameras at 10 Hz, /joint_states at 100 Hz, one mutually exclusive callback group) under
``MultiThreadedExecutor(4)`` (what the nodes ran before) and ``SingleThreadedExecutor`` (what
``wayvla_ros.run.run_node`` runs now), side by side in the same rounds.

    python bench/node_executor.py [--seconds 8] [--repeats 3]

The sim bridge runs as a process (`bringup_scripts/ros2_run.sh wayvla_sim_bridge sim_bridge`); each round starts
one subscriber process per executor kind, one after the other, and reads its CPU time (process_time, every
thread) and the messages its callbacks received. Prints `name: value unit (spread)` lines, the headline (the CPU
ratio) last.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("multi_threaded", "single_threaded")


def spread(x: list[float], fmt: str = ".1f") -> str:
    a = np.asarray(x, dtype=float)
    return f"(min {a.min():{fmt}}, max {a.max():{fmt}}, n={len(a)})"


def child(kind: str, seconds: float) -> None:
    """One subscriber node spun by `kind` for `seconds` after a 2 s start: prints its figures as JSON."""
    import rclpy
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from sensor_msgs.msg import Image, JointState

    from wayvla_core.profiles import get_profile
    from wayvla_ros.qos import SENSOR

    rclpy.init()
    node = rclpy.create_node("executor_bench")
    got = {"images": 0, "joint_states": 0}
    group = MutuallyExclusiveCallbackGroup()

    def count(key: str):
        return lambda _msg: got.__setitem__(key, got[key] + 1)

    for cam in get_profile("dual_arm").camera_names:
        node.create_subscription(Image, f"/camera/{cam}/image_raw", count("images"), SENSOR, callback_group=group)
    node.create_subscription(JointState, "/joint_states", count("joint_states"), SENSOR, callback_group=group)
    executor = MultiThreadedExecutor(num_threads=4) if kind == "multi_threaded" else SingleThreadedExecutor()
    executor.add_node(node)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:  # discovery and the first messages
        executor.spin_once(timeout_sec=0.05)
    c0, w0, n0 = time.process_time(), time.monotonic(), dict(got)
    while time.monotonic() < w0 + seconds:
        executor.spin_once(timeout_sec=0.05)
    wall = time.monotonic() - w0
    print(json.dumps({"cpu_pct": 100.0 * (time.process_time() - c0) / wall,
                      "images_hz": (got["images"] - n0["images"]) / wall,
                      "joint_states_hz": (got["joint_states"] - n0["joint_states"]) / wall}), flush=True)
    os._exit(0)  # the executor's threads need no teardown


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per subscriber run")
    ap.add_argument("--repeats", type=int, default=3, help="rounds (each runs every executor kind once)")
    ap.add_argument("--child", choices=KINDS, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(a.child, a.seconds)
    if a.seconds <= 0 or a.repeats < 1:
        sys.exit("--seconds must be > 0 and --repeats >= 1")
    import domain_coordinator

    res: dict[str, list[dict]] = {k: [] for k in KINDS}
    with domain_coordinator.domain_id() as domain:
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE=os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"))
        (ROOT / "log").mkdir(exist_ok=True)
        log = open(ROOT / "log" / "bench_node_executor_sim.log", "wb")
        sim = subprocess.Popen([str(ROOT / "bringup_scripts" / "ros2_run.sh"), "wayvla_sim_bridge", "sim_bridge"],
                               env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            time.sleep(3.0)  # the bridge loads its scene
            for _ in range(a.repeats):
                for kind in KINDS:
                    out = subprocess.run([sys.executable, __file__, "--child", kind, "--seconds", str(a.seconds)],
                                         env=env, capture_output=True, text=True, timeout=a.seconds + 60)
                    if out.returncode != 0 or not out.stdout.strip():
                        sys.exit(f"the {kind} subscriber failed (exit {out.returncode}): {out.stderr[-2000:]}")
                    res[kind].append(json.loads(out.stdout.strip().splitlines()[-1]))
        finally:
            sim.send_signal(signal.SIGINT)
            sim.wait(timeout=15)
            log.close()
    for kind in KINDS:
        for key, unit in (("images_hz", "Hz"), ("joint_states_hz", "Hz"), ("cpu_pct", "% of a core")):
            x = [r[key] for r in res[kind]]
            print(f"{kind}_{key}_median: {np.median(x):.1f} {unit} {spread(x)}")
    ratios = [m["cpu_pct"] / max(s["cpu_pct"], 1e-6)
              for m, s in zip(res["multi_threaded"], res["single_threaded"], strict=True)]
    print(f"spin cpu multi_threaded/single_threaded ratio: {np.median(ratios):.1f} x {spread(ratios)}")


if __name__ == "__main__":
    main()
