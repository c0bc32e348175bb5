"""Test process: a recorder whose executor never runs (as on a machine with no CPU to spare) is stopped
while its subscription's queue holds every message; prints {"published": N, "received": M, "log": ...}.

    python starved_recorder.py OUTPUT_BAG N [signal|twice|none]

signal (default): one stop signal, then close() once the drain has shut the context down; twice: a second
signal at once (it cuts the drain short); none: close() with no signal at all (the executor ended otherwise).
"""

from __future__ import annotations

import json
import signal
import sys
import time

import rclpy
from sensor_msgs.msg import JointState

from wayvla_ros.qos import RELIABLE
from wayvla_telemetry.recorder import RecorderNode


def main() -> None:
    out, n = sys.argv[1], int(sys.argv[2])
    how = sys.argv[3] if len(sys.argv) > 3 else "signal"
    rclpy.init(args=["starved_recorder", "--ros-args", "-p", f"output:={out}", "-p", "topics:=['/starved']"])
    talker = rclpy.create_node("starved_talker")
    pub = talker.create_publisher(JointState, "/starved", RELIABLE)
    recorder = None
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # the recorder subscribes once it sees the publisher in the graph
        recorder = recorder or RecorderNode()
        recorder.scan()
        if "/starved" in recorder.subs and pub.get_subscription_count() == 1:
            break
        time.sleep(0.05)
    else:
        sys.exit("the recorder never subscribed to /starved")
    time.sleep(0.5)  # let the subscription finish matching on its side too
    for i in range(n):
        pub.publish(JointState(name=["j"], position=[float(i)]))
    time.sleep(0.5)  # delivered into the subscription's queue; no executor takes them
    if how != "none":
        recorder._on_signal(signal.SIGINT)
        if how == "twice":
            recorder._on_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        while rclpy.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
    stopped = not rclpy.ok() or how == "none"
    recorder.close()
    print(json.dumps({"published": n, "received": recorder.received.get("/starved", 0), "stopped": stopped}))


if __name__ == "__main__":
    main()
