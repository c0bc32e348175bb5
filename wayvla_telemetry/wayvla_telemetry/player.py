"""Player: republish a bag's messages with their original relative timing, like `ros2 bag play`.

    ros2 run wayvla_telemetry player BAG [--rate R] [--topics T ...] [--loop] [--clock [HZ]] [--delay S]

Messages go out serialized, exactly as recorded, on publishers of each topic's own type with the
recorded publisher QoS. `--clock` publishes the bag time on /clock (rosgraph_msgs/Clock) so nodes
started with use_sim_time follow the recording.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args

from wayvla_telemetry.bagfile import BagError, iter_messages, open_bag
from wayvla_telemetry.typestore import import_msg_class


def publisher_qos(offered: list) -> QoSProfile:
    """Reliable unless every recorded publisher was best effort; transient local if all were."""
    best_effort = bool(offered) and all(q.reliability.name == "BEST_EFFORT" for q in offered)
    latched = bool(offered) and all(q.durability.name == "TRANSIENT_LOCAL" for q in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _sleep_until(deadline: float) -> None:
    """Plain sleeps (no busy wait): a process that sleeps is woken promptly by the scheduler even when the
    cores are busy, while a spinning one is not."""
    while (left := deadline - time.monotonic()) > 0:
        time.sleep(left)


class Player:
    def __init__(self, node: Node, bag: str, rate: float, topics: list[str] | None, clock_hz: float) -> None:
        if rate <= 0:
            raise BagError(f"--rate {rate}: the rate must be positive")
        self.node, self.bag, self.rate, self.clock_hz = node, bag, rate, clock_hz
        self.reader = open_bag(bag)
        conns = [c for c in self.reader.connections if topics is None or c.topic in topics]
        if topics is not None and (missing := set(topics) - {c.topic for c in conns}):
            raise BagError(f"{bag}: no topic(s) {sorted(missing)} in this bag; it has "
                           f"{sorted({c.topic for c in self.reader.connections})}")
        self.pubs = {}
        for c in conns:
            try:
                cls = import_msg_class(c.msgtype)
            except (ImportError, ValueError) as e:
                node.get_logger().warning(f"skipping {c.topic}: {e}")
                continue
            if c.topic not in self.pubs:
                self.pubs[c.topic] = node.create_publisher(cls, c.topic, publisher_qos(c.ext.offered_qos_profiles))
        self.clock_pub = None
        if clock_hz > 0:
            from rosgraph_msgs.msg import Clock
            self.clock_pub = node.create_publisher(Clock, "/clock", 10)
        self.published = 0
        self.lateness_ms: list[float] = []  # publish time - due time, per message
        self.stopped = False

    def _clock(self, bag_ns: int) -> None:
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock
        if bag_ns < self.last_clock:
            return  # /clock never goes backwards within one pass
        self.last_clock = bag_ns
        self.clock_pub.publish(Clock(clock=Time(sec=bag_ns // 1_000_000_000, nanosec=bag_ns % 1_000_000_000)))

    def play_once(self) -> int:
        """Play the bag through once; returns the number of messages published."""
        t_wall0 = t_bag0 = None
        next_clock, self.last_clock = 0.0, -1
        conns = [c for c in self.reader.connections if c.topic in self.pubs]
        for conn, t_ns, data in iter_messages(self.reader, [c.topic for c in conns]):
            if self.stopped or not rclpy.ok():
                break
            if t_wall0 is None:
                t_wall0, t_bag0 = time.monotonic(), t_ns
            due = t_wall0 + (t_ns - t_bag0) / 1e9 / self.rate
            while self.clock_pub is not None and next_clock < due - 0.002:  # /clock ticks while waiting
                _sleep_until(max(next_clock, time.monotonic()))
                now = time.monotonic()
                self._clock(min(t_ns, t_bag0 + round((now - t_wall0) * self.rate * 1e9)))
                next_clock = now + 1.0 / self.clock_hz
            _sleep_until(due)
            if self.clock_pub is not None:
                self._clock(t_ns)
            self.lateness_ms.append((time.monotonic() - due) * 1e3)
            self.pubs[conn.topic].publish(bytes(data))
            self.published += 1
        return self.published


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv if argv is None else argv
    ap = argparse.ArgumentParser(prog="player", description="Republish a rosbag2 bag with its original timing.")
    ap.add_argument("bag", help="rosbag2 directory")
    ap.add_argument("--rate", type=float, default=1.0, help="playback speed factor (2 = twice as fast)")
    ap.add_argument("--topics", nargs="+", default=None, help="only these topics (default: all)")
    ap.add_argument("--loop", action="store_true", help="play again from the start until stopped")
    ap.add_argument("--clock", type=float, nargs="?", const=100.0, default=0.0, metavar="HZ",
                    help="publish /clock with the bag time (default 100 Hz when given without a value)")
    ap.add_argument("--delay", type=float, default=1.0, help="seconds to wait after creating the publishers, so "
                                                             "subscribers can match before the first message")
    ap.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                    help="before playing, wait (up to 60 s) until every topic has N matched subscriptions")
    a = ap.parse_args(remove_ros_args(argv)[1:])
    rclpy.init(args=argv)
    node = rclpy.create_node("player")
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    rc = 0
    try:
        player = Player(node, a.bag, a.rate, a.topics, a.clock)
        node.get_logger().info(f"playing {a.bag} ({len(player.pubs)} topics) at rate {a.rate}")
        deadline = time.monotonic() + 60
        while rclpy.ok() and time.monotonic() < deadline and any(
                p.get_subscription_count() < a.wait_subscribers for p in player.pubs.values()):
            time.sleep(0.05)
        time.sleep(max(0.0, a.delay))
        while rclpy.ok():
            player.play_once()
            if not a.loop:
                break
            player.reader.close()
            player.reader = open_bag(a.bag)
        late = sorted(player.lateness_ms) or [0.0]
        print(f"[INFO] [player]: published {player.published} messages; lateness vs the bag's timing: median "
              f"{late[len(late) // 2]:.2f} ms, p75 {late[int(0.75 * len(late))]:.2f} ms, p90 "
              f"{late[int(0.9 * len(late))]:.2f} ms, max {late[-1]:.2f} ms",
              flush=True)
        time.sleep(0.2)  # let reliable messages still in the send queue leave before the publishers go away
    except BagError as e:
        print(f"player: error: {e}", file=sys.stderr, flush=True)
        rc = 2
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(rc)
