"""Sim bridge throughput: physics steps per second, ms per rendered frame per camera, and the real-time
factor the bridge node achieves with three cameras at 10 Hz, measured from a subscriber.

    python bench/sim_bridge.py [--seconds 10] [--image-size 224] [--repeats 5]

Part 1 times `DualArmSim` in this process (one thread). Part 2 starts the node as a process
(`bringup_scripts/ros2_run.sh wayvla_sim_bridge sim_bridge`, `publish_clock:=true` so header stamps
are simulated time) and, per one-second window of wall-clock arrival time, computes the simulated
seconds that passed (real-time factor), the /joint_states rate and each camera's frame rate.
Prints `name: value unit (spread)` lines, the headline (real-time factor) last.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from wayvla_core.profiles import get_profile  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CAMERAS = get_profile("dual_arm").camera_names


def spread(x: list[float] | np.ndarray, fmt: str = ".1f") -> str:
    x = np.asarray(x, dtype=float)
    return f"(min {x.min():{fmt}}, max {x.max():{fmt}}, n={len(x)})"


def bench_physics_and_render(image_size: int, repeats: int) -> None:
    from wayvla_sim.sim import TASKS, DualArmSim

    sim = DualArmSim(image_size=image_size)
    for task in TASKS:
        sim.reset(task, 0)
        sim.set_command(sim.joint_positions())
        rates = []
        for _ in range(repeats):
            n = 1200  # 2 simulated seconds at 1/600 s
            t0 = time.perf_counter()
            sim.step(n)
            rates.append(n / (time.perf_counter() - t0))
        print(f"physics_steps_per_s_{task}: {np.median(rates):.0f} steps/s {spread(rates, '.0f')} "
              f"(dt {sim.dt * 1e3:.3f} ms, {1 / sim.dt:.0f} steps per simulated second)")
    sim.reset("pepper_banana", 0)
    for cam in CAMERAS:
        sim.render(cam)  # context and textures
        ms = []
        for _ in range(repeats * 6):
            sim.step(6)
            t0 = time.perf_counter()
            sim.render(cam)
            ms.append((time.perf_counter() - t0) * 1e3)
        print(f"render_ms_{cam}_{image_size}px: {np.median(ms):.2f} ms {spread(ms, '.2f')}")
    sim.close()


def bench_node(seconds: float, image_size: int) -> None:
    import domain_coordinator
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import Image, JointState

    from wayvla_msgs.srv import TaskStatus
    from wayvla_ros.convert import seconds_from_stamp
    from wayvla_ros.qos import SENSOR

    with domain_coordinator.domain_id() as domain:
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                   # env.sh's discovery range (the DDS profile decides it), localhost-only otherwise
                   ROS_AUTOMATIC_DISCOVERY_RANGE=os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"))
        (ROOT / "log").mkdir(exist_ok=True)
        log = open(ROOT / "log" / "bench_sim_bridge_node.log", "wb")
        proc = subprocess.Popen([str(ROOT / "bringup_scripts" / "ros2_run.sh"), "wayvla_sim_bridge", "sim_bridge",
                                 "--ros-args", "-p", "publish_clock:=true", "-p", f"image_size:={image_size}",
                                 "-p", "camera_rate_hz:=10.0"], env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        context = Context()
        rclpy.init(context=context, domain_id=domain)
        node = rclpy.create_node("sim_bridge_bench", context=context)
        js: list[tuple[float, float]] = []  # (wall arrival, sim stamp)
        frames: dict[str, list[float]] = {c: [] for c in CAMERAS}
        node.create_subscription(JointState, "/joint_states",
                                 lambda m: js.append((time.monotonic(), seconds_from_stamp(m.header.stamp))), SENSOR)
        for c in CAMERAS:
            node.create_subscription(Image, f"/camera/{c}/image_raw",
                                     lambda m, c=c: frames[c].append(time.monotonic()), SENSOR)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            deadline = time.monotonic() + 60
            while not any(frames.values()) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.1)
            if not any(frames.values()):
                sys.exit(f"the bridge node published no images within 60 s; see {log.name}")
            t_start = time.monotonic() + 1.0  # skip the first second (discovery, first frames)
            while time.monotonic() < t_start + seconds:
                executor.spin_once(timeout_sec=0.05)
            client = node.create_client(TaskStatus, "/sim/task_status")
            client.wait_for_service(timeout_sec=5)
            fut = client.call_async(TaskStatus.Request())
            while not fut.done():
                executor.spin_once(timeout_sec=0.05)
            status = fut.result().message
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)
            node.destroy_node()
            rclpy.shutdown(context=context)
            log.close()

    wall = np.array([w for w, _ in js])
    stamp = np.array([s for _, s in js])
    rtf, js_hz, cam_hz = [], [], {c: [] for c in CAMERAS}
    for w0 in np.arange(t_start, t_start + seconds - 0.999, 1.0):
        sel = (wall >= w0) & (wall < w0 + 1.0)
        if sel.sum() > 1:
            rtf.append((stamp[sel][-1] - stamp[sel][0]) / (wall[sel][-1] - wall[sel][0]))
            js_hz.append(float(sel.sum()))
        for c in CAMERAS:
            f = np.asarray(frames[c])
            cam_hz[c].append(float(((f >= w0) & (f < w0 + 1.0)).sum()))
    counters = dict(kv.split("=") for kv in status.split())
    print(f"node_counters: frames_dropped {counters.get('frames_dropped')}, lag_resets {counters.get('lag_resets')}, "
          f"frames_rendered {counters.get('frames_rendered')}")
    for c in CAMERAS:
        print(f"node_camera_rate_{c}: {np.median(cam_hz[c]):.1f} Hz {spread(cam_hz[c])}")
    print(f"node_joint_state_rate: {np.median(js_hz):.1f} Hz {spread(js_hz)}")
    sel = (wall >= t_start) & (wall < t_start + seconds)
    overall = (stamp[sel][-1] - stamp[sel][0]) / (wall[sel][-1] - wall[sel][0])
    print(f"node_real_time_factor_1s_windows: {np.median(rtf):.3f} x {spread(rtf, '.3f')}")
    print(f"node_real_time_factor_3cams_10hz_{image_size}px: {overall:.3f} x (simulated / wall-clock seconds over "
          f"{seconds:.0f} s, from /joint_states stamps at the subscriber)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="node measurement time, s")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} CPUs, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    bench_physics_and_render(a.image_size, a.repeats)
    bench_node(a.seconds, a.image_size)


if __name__ == "__main__":
    main()
