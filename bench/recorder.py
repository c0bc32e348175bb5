"""Sustained recording: joint states at 500 Hz and three 224x224 RGB image streams at 30 Hz into the
recorder node (a real process, started with bringup_scripts/ros2_run.sh), with a second process loading both cores.

    python bench/recorder.py [--seconds 20] [--repeats 1] [--storage counter mcap sqlite3]
                             [--transports udp shm] [--load-threads 2] [--stall-ms 0 --stall-every-s 2]

Side by side: a baseline subscriber that only counts (what the transport delivers to a Python node on
this machine), and the recorder with each storage plugin; each over the stack's transport (`udp`:
bringup_scripts/fastdds_profile.xml, UDPv4 on loopback, what env.sh sets up) and over the one it replaced
(`shm`: rmw_fastrtps's LOCALHOST default, shared memory + UDP). The load: one more process whose
`--load-threads` threads (default 2, one per core of the 2-core machine) hash 1 MB buffers in a loop (hashlib
releases the GIL, so each thread keeps a core busy), at the same priority as the publisher and the recorder, for
the whole run. `--stall-ms` also SIGSTOPs the recorder that long every `--stall-every-s` (a recorder swapped
out: what the DDS buffers must absorb). Prints, per configuration, the median and spread over repeats of:
messages lost (published minus recorded, target 0), delivery latency (header stamp at publish -> the recorder's
DDS receive stamp; for the counter, -> its Python callback) p50 / p99 / max for joint states and images, the
publisher's time inside publish() for an image, recorder CPU share (% of one core, user + system, over the
publishing window), MB/s written and the recorder's peak RSS; the headline figures, messages lost, last. The
defaults take about 3 min; `--seconds 60 --repeats 3` is the long run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from wayvla_core.profiles import get_profile

ROOT = Path(__file__).resolve().parents[1]
CAMERAS = get_profile("dual_arm").camera_names
PROFILE = ROOT / "bringup_scripts" / "fastdds_profile.xml"
JOINTS = "/joint_states"


def transport_env(transport: str) -> dict[str, str]:
    """The environment of one transport: `udp` = the stack's profile (env.sh's), `shm` = rmw_fastrtps's LOCALHOST
    default (shared memory + UDP, the stack's transport before the profile)."""
    env = {k: v for k, v in os.environ.items() if k not in ("FASTRTPS_DEFAULT_PROFILES_FILE",
                                                            "FASTDDS_DEFAULT_PROFILES_FILE",
                                                            "FASTDDS_BUILTIN_TRANSPORTS")}
    if transport == "udp":
        env.update(FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE), FASTDDS_DEFAULT_PROFILES_FILE=str(PROFILE),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="SYSTEM_DEFAULT")
    elif transport == "shm":
        env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    else:
        raise SystemExit(f"unknown transport '{transport}' (udp, shm)")
    return env


def stamp_ns(data: bytes) -> int:
    """The header stamp of a serialized JointState / Image (CDR: 4-byte encapsulation, then sec, nanosec)."""
    sec, nsec = struct.unpack_from("<iI", data, 4)
    return sec * 1_000_000_000 + nsec


def load(threads: int) -> None:
    """Child process, the load: `threads` threads hashing 1 MB buffers until killed (hashlib releases the GIL)."""
    import hashlib
    import threading
    buf = os.urandom(1 << 20)

    def spin() -> None:
        while True:
            hashlib.sha256(buf).digest()

    for _ in range(threads):
        threading.Thread(target=spin, daemon=True).start()
    while True:
        time.sleep(3600)


def publisher(seconds: float, count_file: str) -> None:
    """Child process: publish the streams on one absolute schedule, then write the counts and the time spent in
    publish() per image."""
    import rclpy
    from sensor_msgs.msg import Image, JointState

    from wayvla_ros.qos import SENSOR
    rclpy.init()
    node = rclpy.create_node("bench_publisher")
    js_pub = node.create_publisher(JointState, JOINTS, SENSOR)
    cams = {c: node.create_publisher(Image, f"/camera/{c}/image_raw", SENSOR) for c in CAMERAS}
    names = [f"{s}_joint_{i}" for s in ("left", "right") for i in range(1, 8)] + ["left_gripper", "right_gripper"]
    js = JointState(name=names, position=[0.0] * 16, velocity=[0.0] * 16, effort=[])
    imgs = {c: Image(height=224, width=224, encoding="rgb8", step=224 * 3, data=bytes(224 * 224 * 3)) for c in CAMERAS}
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(p.get_subscription_count() < 1 for p in [js_pub, *cams.values()]):
        time.sleep(0.05)
    time.sleep(0.5)
    counts = {JOINTS: 0, **{f"/camera/{c}/image_raw": 0 for c in CAMERAS}}
    image_publish_s: list[float] = []
    t0 = time.monotonic()
    next_js, next_img = t0, t0
    while (now := time.monotonic()) < t0 + seconds:
        if now >= next_js:
            js.header.stamp = node.get_clock().now().to_msg()
            js.position[0] = float(counts[JOINTS])
            js_pub.publish(js)
            counts[JOINTS] += 1
            next_js += 1 / 500
        if now >= next_img:
            for c, pub in cams.items():
                imgs[c].header.stamp = node.get_clock().now().to_msg()
                t = time.perf_counter()
                pub.publish(imgs[c])
                image_publish_s.append(time.perf_counter() - t)
                counts[f"/camera/{c}/image_raw"] += 1
            next_img += 1 / 30
        time.sleep(max(0.0, min(next_js, next_img) - time.monotonic()))
    Path(count_file).write_text(json.dumps({"counts": counts, "seconds": time.monotonic() - t0,
                                            "image_publish_s": image_publish_s}))
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()


def counter(count_file: str) -> None:
    """Child process, the baseline: bare raw subscriptions that only count (and note each message's latency to
    the callback), with the recorder's QoS and executor, until SIGINT. Losses here are the transport's, not the
    recorder's."""
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, JointState

    from wayvla_ros.run import run_node
    counts = {JOINTS: 0, **{f"/camera/{c}/image_raw": 0 for c in CAMERAS}}
    latency: dict[str, list[float]] = {t: [] for t in counts}

    def on_message(topic: str, data: bytes) -> None:
        counts[topic] += 1
        latency[topic].append((time.time_ns() - stamp_ns(data)) / 1e6)

    def make():
        node = rclpy.create_node("bench_counter")
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic in counts:
            cls = JointState if topic == JOINTS else Image
            node.create_subscription(cls, topic, lambda data, t=topic: on_message(t, data), qos, raw=True)
            print(f"recording {topic}", flush=True)
        return node

    run_node(make, args=[])
    Path(count_file).write_text(json.dumps({"counts": counts, "latency_ms": latency}))


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q / 100 * len(xs)))] if xs else float("nan")


def _stall(pid: int, stall_s: float, every_s: float, stop: threading.Event) -> None:
    """SIGSTOP `pid` for `stall_s` every `every_s` until `stop` (a recorder swapped out or under a debugger)."""
    while not stop.wait(every_s):
        os.kill(pid, signal.SIGSTOP)
        time.sleep(stall_s)
        os.kill(pid, signal.SIGCONT)


def run_once(seconds: float, storage: str, domain: int, tmp: Path, transport: str | None, load_threads: int,
             stall_s: float = 0.0, stall_every_s: float = 2.0) -> dict:
    """One run; `transport` None = this process's environment as it is (env.sh's: what the tests check)."""
    from rosbags.rosbag2 import Reader
    env = dict(transport_env(transport) if transport else os.environ, ROS_DOMAIN_ID=str(domain))
    tmp.mkdir(parents=True)
    bag, counts_file = tmp / f"bag_{storage}", tmp / f"counts_{storage}.json"
    log_path = tmp / f"recorder_{storage}.log"
    log = open(log_path, "wb")
    if storage == "counter":
        cmd = [sys.executable, __file__, "--counter", "--count-file", str(tmp / "received.json")]
    else:
        cmd = [str(ROOT / "bringup_scripts" / "ros2_run.sh"), "wayvla_telemetry", "recorder", "--ros-args", "-p",
               f"output:={bag}", "-p", f"storage:={storage}", "-p", "exclude:=['/rosout', '/parameter_events']"]
    rec = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    hog = pub = None
    stalls_done = threading.Event()
    try:
        if load_threads:
            hog = subprocess.Popen([sys.executable, __file__, "--load", str(load_threads)], start_new_session=True)
        pub = subprocess.Popen([sys.executable, __file__, "--publisher", "--seconds", str(seconds),
                                "--count-file", str(counts_file)], env=env)
        # The publishing window starts once the recorder has subscribed to all four streams.
        while "recording /joint_states" not in log_path.read_text(errors="replace") \
                or log_path.read_text(errors="replace").count("/camera/") < 3:
            time.sleep(0.05)
            if pub.poll() is not None or rec.poll() is not None:
                raise RuntimeError(f"publisher or recorder ended early; see {log_path}")
        time.sleep(0.5)
        cpu0, t0 = _cpu_s(rec.pid), time.monotonic()
        if stall_s:
            staller = threading.Thread(target=_stall, args=(rec.pid, stall_s, stall_every_s, stalls_done), daemon=True)
            staller.start()
        pub.wait(timeout=seconds + 120)
        if stall_s:
            stalls_done.set()
            staller.join()
        cpu1, t1 = _cpu_s(rec.pid), time.monotonic()
        status = Path(f"/proc/{rec.pid}/status").read_text()
        rss_mb = int(next(ln for ln in status.splitlines() if ln.startswith("VmHWM:")).split()[1]) / 1024
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
    finally:
        stalls_done.set()
        if rec.poll() is None:
            os.kill(rec.pid, signal.SIGCONT)
        for p in (hog, pub):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        if rec.poll() is None:
            os.killpg(rec.pid, signal.SIGKILL)
        log.close()
    info = json.loads(counts_file.read_text())
    if storage == "counter":
        received = json.loads((tmp / "received.json").read_text())
        got, latency, size = received["counts"], received["latency_ms"], 0
    else:
        latency = {t: [] for t in info["counts"]}
        with Reader(bag) as r:
            got = {c.topic: c.msgcount for c in r.connections}
            for c, t_ns, raw in r.messages():
                if c.topic in latency:
                    latency[c.topic].append((t_ns - stamp_ns(raw)) / 1e6)
        size = sum(f.stat().st_size for f in bag.iterdir())
    lost = sum(n - got.get(t, 0) for t, n in info["counts"].items())
    if lost:
        print(f"{storage} {transport}: lost per topic {({t: n - got.get(t, 0) for t, n in info['counts'].items()})}",
              file=sys.stderr)
    images = [x for t, v in latency.items() if t != JOINTS for x in v]
    return {"lost": lost, "lost_per_topic": {t: n - got.get(t, 0) for t, n in info["counts"].items()},
            "rss_mb": rss_mb, "published": sum(info["counts"].values()),
            "cpu_pct": 100 * (cpu1 - cpu0) / (t1 - t0),
            "mb_s": size / 1e6 / info["seconds"], "rate_hz": info["counts"][JOINTS] / info["seconds"],
            "js_p50": _pct(latency[JOINTS], 50), "js_p99": _pct(latency[JOINTS], 99), "js_max": max(latency[JOINTS]),
            "img_p50": _pct(images, 50), "img_p99": _pct(images, 99), "img_max": max(images),
            "img_publish_ms_p50": 1e3 * _pct(info["image_publish_s"], 50),
            "img_publish_ms_p99": 1e3 * _pct(info["image_publish_s"], 99)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="publishing time per run, s")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--storage", nargs="+", default=["counter", "mcap", "sqlite3"],
                    choices=["counter", "mcap", "sqlite3"],
                    help="storage plugins to record with; 'counter' = baseline subscriber that only counts")
    ap.add_argument("--transports", nargs="+", default=["udp", "shm"], choices=["udp", "shm"],
                    help="udp: the stack's DDS profile; shm: rmw_fastrtps's LOCALHOST default (before the profile)")
    ap.add_argument("--load-threads", type=int, default=2, help="busy threads of the load process; 0 = no load")
    ap.add_argument("--stall-ms", type=float, default=0.0,
                    help="SIGSTOP the recorder this long every --stall-every-s (a recorder swapped out); 0 = never")
    ap.add_argument("--stall-every-s", type=float, default=2.0)
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--counter", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--load", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--count-file", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.publisher:
        publisher(a.seconds, a.count_file)
        return
    if a.counter:
        counter(a.count_file)
        return
    if a.load is not None:
        load(a.load)
        return
    import domain_coordinator
    from tqdm import tqdm
    configs = [(s, t) for s in a.storage for t in a.transports]
    results: dict[str, list[dict]] = {f"{s}_{t}": [] for s, t in configs}
    print(f"machine: {os.cpu_count()} CPUs; load: {a.load_threads} busy thread(s) in a second process; "
          f"{a.seconds:.0f} s per run, {a.repeats} repeat(s)"
          + (f"; the recorder stopped {a.stall_ms:.0f} ms every {a.stall_every_s:g} s" if a.stall_ms else ""))
    with domain_coordinator.domain_id() as domain, tempfile.TemporaryDirectory() as d:
        runs = [(s, t, i) for i in range(a.repeats) for s, t in configs]  # interleaved: side by side, same load
        for s, t, i in tqdm(runs, desc="recording runs", file=sys.stderr):
            results[f"{s}_{t}"].append(run_once(a.seconds, s, domain, Path(d) / f"{s}_{t}_{i}", t, a.load_threads,
                                                 a.stall_ms / 1e3, a.stall_every_s))

    def fig(vals: list[float]) -> str:
        spread = f" (min {min(vals):.2f}, max {max(vals):.2f})" if len(vals) > 1 else ""
        return f"{statistics.median(vals):.2f}{spread}"

    for s, rs in results.items():
        print(f"{s}_published_messages: {fig([r['published'] for r in rs])} messages")
        print(f"{s}_joint_state_rate: {fig([r['rate_hz'] for r in rs])} Hz")
        for k, what in (("js", "joint state"), ("img", "image")):
            print(f"{s}_{what.replace(' ', '_')}_latency: p50 {fig([r[k + '_p50'] for r in rs])}, "
                  f"p99 {fig([r[k + '_p99'] for r in rs])}, max {fig([r[k + '_max'] for r in rs])} ms")
        print(f"{s}_image_publish_call: p50 {fig([r['img_publish_ms_p50'] for r in rs])}, "
              f"p99 {fig([r['img_publish_ms_p99'] for r in rs])} ms")
        print(f"{s}_recorder_cpu: {fig([r['cpu_pct'] for r in rs])} % of one core")
        if not s.startswith("counter"):
            print(f"{s}_written: {fig([r['mb_s'] for r in rs])} MB/s")
        print(f"{s}_recorder_peak_rss: {fig([r['rss_mb'] for r in rs])} MB")
    for s, rs in results.items():
        print(f"{s}_messages_lost: {fig([r['lost'] for r in rs])} messages")


if __name__ == "__main__":
    main()
