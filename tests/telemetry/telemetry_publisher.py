"""Test publisher process: joint states (30 Hz, sensor QoS), images (10 Hz, sensor QoS), plan requests,
plans and executor states (reliable), each message carrying its sequence number.

    python telemetry_publisher.py --seconds S --wait-subscribers N --count-file OUT.json [--times-file T.json]

It waits until every publisher has N matched subscriptions, publishes for S seconds on one timer
per stream, then writes {topic: published count} to the count file (and {topic: [wall-clock time of each
publish, s]} to the times file).
"""

from __future__ import annotations

import argparse
import json
import signal
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image, JointState

from wayvla_msgs.msg import ExecutorState, PlanRequest, WaypointPlan
from wayvla_ros.qos import RELIABLE, SENSOR


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--wait-subscribers", type=int, default=1)
    ap.add_argument("--wait-sensor-subscribers", type=int, default=None,
                    help="matched subscriptions to wait for on the two sensor topics (default: --wait-subscribers)")
    ap.add_argument("--count-file", required=True)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--times-file", help="write each message's publish time (time.time(), s) per topic here")
    a = ap.parse_args()
    rclpy.init()
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    node = rclpy.create_node("telemetry_test_publisher")
    n = a.image_size
    streams = {  # topic: (publisher, period s, make(seq))
        "/joint_states": (node.create_publisher(JointState, "/joint_states", SENSOR), 1 / 30,
                          lambda i: JointState(name=["j"], position=[float(i)])),
        "/camera/external/image_raw": (node.create_publisher(Image, "/camera/external/image_raw", SENSOR), 0.1,
                                       lambda i: Image(height=n, width=n, encoding="rgb8", step=3 * n,
                                                       data=bytes([i % 256]) * (3 * n * n),
                                                       header=_hdr(node, i))),
        "/wayvla/plan_request": (node.create_publisher(PlanRequest, "/wayvla/plan_request", RELIABLE), 0.25,
                                 lambda i: PlanRequest(request_id=i + 1)),
        "/wayvla/plan": (node.create_publisher(WaypointPlan, "/wayvla/plan", RELIABLE), 0.25,
                         lambda i: WaypointPlan(request_id=i + 1, decoder="block_ar", backbone_passes=8)),
        "/wayvla/executor_state": (node.create_publisher(ExecutorState, "/wayvla/executor_state", RELIABLE), 1 / 30,
                                   lambda i: ExecutorState(phase="moving", segment_tick=i)),
    }
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    deadline = time.monotonic() + 60
    sensor_n = a.wait_subscribers if a.wait_sensor_subscribers is None else a.wait_sensor_subscribers
    need = {t: sensor_n if t in ("/joint_states", "/camera/external/image_raw") else a.wait_subscribers
            for t in streams}
    while rclpy.ok() and time.monotonic() < deadline and any(
            p.get_subscription_count() < need[t] for t, (p, _, _) in streams.items()):
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.5)  # let the subscriptions finish matching on the subscriber side too
    counts = dict.fromkeys(streams, 0)
    times: dict[str, list[float]] = {t: [] for t in streams}

    def tick(topic: str) -> None:
        pub, _, make = streams[topic]
        pub.publish(make(counts[topic]))
        times[topic].append(time.time())
        counts[topic] += 1

    timers = [node.create_timer(period, lambda t=topic: tick(t)) for topic, (_, period, _) in streams.items()]
    end = time.monotonic() + a.seconds
    try:
        while rclpy.ok() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
    except Exception:  # noqa: BLE001 - shut down by a signal mid-spin
        pass
    for t in timers:
        t.cancel()
    with open(a.count_file, "w") as fh:
        json.dump(counts, fh)
    if a.times_file:
        with open(a.times_file, "w") as fh:
            json.dump(times, fh)
    print("published", counts, flush=True)
    time.sleep(1.0)  # reliable messages still in flight are delivered before the writers go away
    node.destroy_node()
    rclpy.try_shutdown()


def _hdr(node, i: int):
    from std_msgs.msg import Header
    return Header(stamp=node.get_clock().now().to_msg(), frame_id=str(i))


if __name__ == "__main__":
    main()
