"""Sustained recording: joint states at 500 Hz and three 224x224 RGB image streams at 30 Hz into the
recorder node (a real process, started with bringup_scripts/ros2_run.sh).

    python bench/recorder.py [--seconds 60] [--repeats 3] [--storage counter mcap sqlite3]
                             [--transports DEFAULT LARGE_DATA]

Side by side: a baseline subscriber that only counts (what the transport delivers to a Python node on
this machine), and the recorder with each storage plugin; each with Fast DDS's default transports and
with its LARGE_DATA builtin transports (FASTDDS_BUILTIN_TRANSPORTS, set for both processes). Prints,
per configuration, the median and spread over repeats of: messages lost (published minus recorded,
target 0), recorder CPU share (% of one core, user + system, over the publishing window), MB/s written
(bag size / publishing time) and the recorder's peak RSS; the headline figures, messages lost, last.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from wayvla_core.profiles import get_profile

ROOT = Path(__file__).resolve().parents[1]
CAMERAS = get_profile("dual_arm").camera_names


def publisher(seconds: float, count_file: str) -> None:
    """Child process: publish the streams on one absolute schedule, then write the counts."""
    import rclpy
    from sensor_msgs.msg import Image, JointState

    from wayvla_ros.qos import SENSOR
    rclpy.init()
    node = rclpy.create_node("bench_publisher")
    js_pub = node.create_publisher(JointState, "/joint_states", SENSOR)
    cams = {c: node.create_publisher(Image, f"/camera/{c}/image_raw", SENSOR) for c in CAMERAS}
    names = [f"{s}_joint_{i}" for s in ("left", "right") for i in range(1, 8)] + ["left_gripper", "right_gripper"]
    js = JointState(name=names, position=[0.0] * 16, velocity=[0.0] * 16, effort=[])
    imgs = {c: Image(height=224, width=224, encoding="rgb8", step=224 * 3, data=bytes(224 * 224 * 3)) for c in CAMERAS}
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(p.get_subscription_count() < 1 for p in [js_pub, *cams.values()]):
        time.sleep(0.05)
    time.sleep(0.5)
    counts = {"/joint_states": 0, **{f"/camera/{c}/image_raw": 0 for c in CAMERAS}}
    t0 = time.monotonic()
    next_js, next_img = t0, t0
    while (now := time.monotonic()) < t0 + seconds:
        if now >= next_js:
            js.header.stamp = node.get_clock().now().to_msg()
            js.position[0] = float(counts["/joint_states"])
            js_pub.publish(js)
            counts["/joint_states"] += 1
            next_js += 1 / 500
        if now >= next_img:
            for c, pub in cams.items():
                imgs[c].header.stamp = node.get_clock().now().to_msg()
                pub.publish(imgs[c])
                counts[f"/camera/{c}/image_raw"] += 1
            next_img += 1 / 30
        time.sleep(max(0.0, min(next_js, next_img) - time.monotonic()))
    Path(count_file).write_text(json.dumps({"counts": counts, "seconds": time.monotonic() - t0}))
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()


def counter(count_file: str) -> None:
    """Child process, the baseline: bare raw subscriptions that only count, with the recorder's QoS and
    executor, until SIGINT. Losses here are the transport's, not the recorder's."""
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, JointState

    from wayvla_ros.run import run_node
    counts = {"/joint_states": 0, **{f"/camera/{c}/image_raw": 0 for c in CAMERAS}}

    def make():
        node = rclpy.create_node("bench_counter")
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic in counts:
            cls = JointState if topic == "/joint_states" else Image
            node.create_subscription(cls, topic, lambda _m, t=topic: counts.__setitem__(t, counts[t] + 1), qos,
                                     raw=True)
            print(f"recording {topic}", flush=True)
        return node

    run_node(make, num_threads=2, args=[])
    Path(count_file).write_text(json.dumps(counts))


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def run_once(seconds: float, storage: str, domain: int, tmp: Path, transports: str = "DEFAULT") -> dict:
    from rosbags.rosbag2 import Reader
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTDDS_BUILTIN_TRANSPORTS=transports)
    tmp.mkdir(parents=True)
    bag, counts_file = tmp / f"bag_{storage}", tmp / f"counts_{storage}.json"
    log = open(tmp / f"recorder_{storage}.log", "wb")
    if storage == "counter":
        cmd = [sys.executable, __file__, "--counter", "--count-file", str(tmp / "received.json")]
    else:
        cmd = [str(ROOT / "bringup_scripts" / "ros2_run.sh"), "wayvla_telemetry", "recorder", "--ros-args", "-p",
               f"output:={bag}", "-p", f"storage:={storage}", "-p", "exclude:=['/rosout', '/parameter_events']"]
    rec = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        pub = subprocess.Popen([sys.executable, __file__, "--publisher", "--seconds", str(seconds),
                                "--count-file", str(counts_file)], env=env)
        # The publishing window starts once the recorder has subscribed to all four streams.
        while "recording /joint_states" not in (tmp / f"recorder_{storage}.log").read_text(errors="replace") \
                or (tmp / f"recorder_{storage}.log").read_text().count("/camera/") < 3:
            time.sleep(0.05)
            if pub.poll() is not None or rec.poll() is not None:
                raise RuntimeError("publisher or recorder ended early")
        time.sleep(0.5)
        cpu0, t0 = _cpu_s(rec.pid), time.monotonic()
        pub.wait(timeout=seconds + 120)
        cpu1, t1 = _cpu_s(rec.pid), time.monotonic()
        status = Path(f"/proc/{rec.pid}/status").read_text()
        rss_mb = int(next(ln for ln in status.splitlines() if ln.startswith("VmHWM:")).split()[1]) / 1024
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
    finally:
        if rec.poll() is None:
            os.killpg(rec.pid, signal.SIGKILL)
        log.close()
    info = json.loads(counts_file.read_text())
    if storage == "counter":
        got, size = json.loads((tmp / "received.json").read_text()), 0
    else:
        with Reader(bag) as r:
            got = {c.topic: c.msgcount for c in r.connections}
        size = sum(f.stat().st_size for f in bag.iterdir())
    lost = sum(n - got.get(t, 0) for t, n in info["counts"].items())
    if lost:
        print(f"{storage}: lost per topic {({t: n - got.get(t, 0) for t, n in info['counts'].items()})}",
              file=sys.stderr)
    return {"lost": lost, "rss_mb": rss_mb, "published": sum(info["counts"].values()),
            "cpu_pct": 100 * (cpu1 - cpu0) / (t1 - t0),
            "mb_s": size / 1e6 / info["seconds"], "rate_hz": info["counts"]["/joint_states"] / info["seconds"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--storage", nargs="+", default=["counter", "mcap", "sqlite3"],
                    choices=["counter", "mcap", "sqlite3"],
                    help="storage plugins to record with; 'counter' = baseline subscriber that only counts")
    ap.add_argument("--transports", nargs="+", default=["DEFAULT", "LARGE_DATA"],
                    help="FASTDDS_BUILTIN_TRANSPORTS values to compare")
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--counter", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--count-file", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.publisher:
        publisher(a.seconds, a.count_file)
        return
    if a.counter:
        counter(a.count_file)
        return
    import domain_coordinator
    from tqdm import tqdm
    configs = [(s, t) for s in a.storage for t in a.transports]
    results: dict[str, list[dict]] = {f"{s}_{t.lower()}": [] for s, t in configs}
    with domain_coordinator.domain_id() as domain, tempfile.TemporaryDirectory() as d:
        runs = [(s, t, i) for i in range(a.repeats) for s, t in configs]  # interleaved: side by side, same load
        for s, t, i in tqdm(runs, desc="recording runs", file=sys.stderr):
            results[f"{s}_{t.lower()}"].append(run_once(a.seconds, s, domain, Path(d) / f"{s}_{t}_{i}", t))

    def fig(vals: list[float]) -> str:
        spread = f" (min {min(vals):.2f}, max {max(vals):.2f})" if len(vals) > 1 else ""
        return f"{statistics.median(vals):.2f}{spread}"

    for s, rs in results.items():
        print(f"{s}_published_messages: {fig([r['published'] for r in rs])} messages")
        print(f"{s}_joint_state_rate: {fig([r['rate_hz'] for r in rs])} Hz")
        print(f"{s}_recorder_cpu: {fig([r['cpu_pct'] for r in rs])} % of one core")
        if not s.startswith("counter"):
            print(f"{s}_written: {fig([r['mb_s'] for r in rs])} MB/s")
        print(f"{s}_recorder_peak_rss: {fig([r['rss_mb'] for r in rs])} MB")
    for s, rs in results.items():
        print(f"{s}_messages_lost: {fig([r['lost'] for r in rs])} messages")


if __name__ == "__main__":
    main()
