"""Recorder node: every topic (or a chosen list) into a rosbag2 bag, like `ros2 bag record`.

    ros2 run wayvla_telemetry recorder --ros-args -p output:=bags/run1 [-p topics:="['/joint_states']"]

The graph is re-scanned on a timer, so topics that appear later are recorded too. Each topic is
subscribed with its own type as serialized (`raw=True`) CDR, with a QoS that matches its publishers
(best effort if any publisher is, transient local if all are), and written with the receive
timestamp. Definitions come from the installed `.msg` files (`typestore.Types`), so any rosbags
reader decodes the bag; a topic whose definition cannot be found is still recorded, raw, and named
in the log and in the bag's `custom_data`. Callbacks only enqueue; a writer thread owns the bag, so
a slow disk delays writing, not receiving. On SIGINT/SIGTERM every message received before the
signal is still written, including those waiting in the subscriptions' queues, and the bag is closed.

What it can lose, and when (bench/recorder.py; docs/reliability.md): nothing that reached its DDS reader, since
the writer thread's queue is unbounded (a disk slower than the stream costs memory, not messages). Before that, a
message is lost only if the recorder's executor falls more than `queue_depth` messages behind on a topic (KEEP_LAST
history: 2 s of 500 Hz joint states at the default 1,000), or if the process is kept off the CPU longer than its
UDP socket buffers last (bringup_scripts/fastdds_profile.xml: ~0.5 s of 500 Hz joints + three 30 Hz 224x224
streams); best-effort topics (sensors) are then gone, reliable ones are resent while the writer's history holds
them.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from wayvla_ros.params import Param, ParameterError, declare_params
from wayvla_ros.run import main_for
from wayvla_telemetry.bagfile import CUSTOM_RAW, CUSTOM_SKIPPED, BagError, SplitBagWriter, TopicSpec
from wayvla_telemetry.typestore import DefinitionError, Types, import_msg_class


def _check_regexes(values: list[str]) -> str | None:
    for v in values:
        try:
            re.compile(v)
        except re.error as e:
            return f"'{v}' is not a regular expression ({e})"
    return None


PARAMS = [
    Param("topics", [""], "topics to record; [''] = every topic discovered, including later ones"),
    Param("exclude", [""], "regular expressions (re.fullmatch) of topics not to record; [''] = none",
          check=_check_regexes),
    Param("output", "", "bag directory to create; empty = bags/<YYYYmmdd-HHMMSS>"),
    Param("storage", "mcap", "rosbag2 storage plugin", choices=("mcap", "sqlite3")),
    Param("split_size_mb", 0.0, "start a new storage file after this many MB of messages; 0 = never", min=0.0),
    Param("split_duration_s", 0.0, "start a new storage file after this many seconds; 0 = never", min=0.0),
    Param("scan_period_s", 0.5, "how often the graph is re-scanned for new topics, s", min=0.02, max=60.0),
    Param("queue_depth", 1000, "history depth of each subscription (messages held while the executor is busy)",
          min=1, max=100000),
]


def _qos_time(d) -> QosTime:  # rclpy Duration -> rosbags QosTime
    ns = int(d.nanoseconds)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def offered_qos(profile: QoSProfile) -> Qos:
    """A publisher's QoS as the bag metadata stores it."""
    return Qos(QosHistory(int(profile.history)), int(profile.depth), QosReliability(int(profile.reliability)),
               QosDurability(int(profile.durability)), _qos_time(profile.deadline), _qos_time(profile.lifespan),
               QosLiveliness(int(profile.liveliness)), _qos_time(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def subscription_qos(publisher_profiles: list[QoSProfile], depth: int) -> QoSProfile:
    """A QoS that matches every publisher: best effort if any offers only that, transient local if all do."""
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in publisher_profiles)
    latched = bool(publisher_profiles) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                               for p in publisher_profiles)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


_STOP = object()


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        self.params = p = declare_params(self, PARAMS)
        self.wanted = {t for t in p["topics"] if t}
        self.exclude = [re.compile(x) for x in p["exclude"] if x]
        out = Path(p["output"] or Path("bags") / datetime.now().strftime("%Y%m%d-%H%M%S"))
        try:
            self.bag = SplitBagWriter(out, p["storage"])
        except (BagError, OSError) as e:
            raise ParameterError(f"parameter 'output': {e}") from e
        self.types = Types()
        self.raw_topics: list[dict] = []  # recorded without a definition
        self.skipped: dict[str, str] = {}  # topic -> why it cannot be recorded
        self.received: dict[str, int] = {}
        self.subs: dict[str, object] = {}
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.write_error: BaseException | None = None
        self._closed = False
        self.writer_thread = threading.Thread(target=self._write_loop, name="bag-writer", daemon=True)
        self.writer_thread.start()
        self._last_rx: dict[str, float] = {}  # topic -> monotonic time of its last message
        self._stop_ns: int | None = None  # receive time of the stop signal
        self._drained: set[str] = set()  # topics that delivered a message received after the stop signal
        self._classes: dict[str, type] = {}  # topic -> its message class (to take from its subscription)
        self._inflight = 0  # message callbacks running now (close() waits for them)
        self._inflight_lock = threading.Lock()
        self.swept = 0  # messages taken by the final sweep after the stop signal
        self._sweep_lock = threading.Lock()  # the drain thread's sweep and close()'s keep each topic in order
        # A stop signal records what reached the subscriptions before it, then shuts down (see _on_signal).
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)
        self._scan_group = MutuallyExclusiveCallbackGroup()
        self.scan()
        self.timer = self.create_timer(p["scan_period_s"], self.scan, callback_group=self._scan_group)
        self.get_logger().info(f"recording {'all topics' if not self.wanted else sorted(self.wanted)} to {out} "
                               f"({p['storage']})")

    def _on_signal(self, *_) -> None:
        """Keep taking messages received before the signal until every topic has delivered one received
        after it or been quiet for 0.3 s (at most 5 s); then take whatever the subscriptions' queues still
        hold (an executor starved of CPU may not have got to it) and shut down. A second signal shuts
        down at once, without the quiet wait; close() still takes what the queues hold from before the first
        signal and closes the bag."""
        if self._stop_ns is not None:
            rclpy.try_shutdown()
            return
        self._stop_ns = time.time_ns()

        def drain() -> None:
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                now = time.monotonic()
                if all(t in self._drained or now - last > 0.3 for t, last in list(self._last_rx.items())):
                    break
                time.sleep(0.01)
            self._sweep()
            rclpy.try_shutdown()

        threading.Thread(target=drain, name="drain", daemon=True).start()

    def _take(self, topic: str) -> tuple[bytes, dict] | None:
        sub = self.subs.get(topic)  # absent for a first callback that beats the assignment below
        if sub is None:
            return None
        try:
            with sub.handle:
                return sub.handle.take_message(self._classes[topic], True)
        except Exception:  # noqa: BLE001 - destroyed or shut down meanwhile
            return None

    def _accept(self, topic: str, data: bytes, info: dict) -> bool:
        """Queue a message for the bag; False (and not queued) if it was received after the stop signal."""
        rx = info.get("received_timestamp") or time.time_ns()
        self._last_rx[topic] = time.monotonic()
        if self._stop_ns is not None and rx > self._stop_ns:
            self._drained.add(topic)
            return False
        with self._inflight_lock:  # the final sweep and a late callback may count the same topic
            self.received[topic] += 1
        self.queue.put((topic, rx, data))
        return True

    def _sweep(self) -> None:
        """Take every message still queued on the subscriptions up to the first one received after the
        stop signal: the quiet rule above only says the executor stopped delivering, not that it caught up."""
        with self._sweep_lock:
            for topic in list(self.subs):
                while (taken := self._take(topic)) is not None:
                    if not self._accept(topic, *taken):
                        break
                    self.swept += 1

    # discovery ----------------------------------------------------------------------------------------
    def _selected(self, topic: str) -> bool:
        if self.wanted and topic not in self.wanted:
            return False
        return not any(rx.fullmatch(topic) for rx in self.exclude)

    def scan(self) -> None:
        for topic, msgtypes in self.get_topic_names_and_types():
            if topic in self.subs or topic in self.skipped or not self._selected(topic):
                continue
            pubs = self.get_publishers_info_by_topic(topic)
            if not pubs:
                continue  # only subscribers so far: wait for a publisher whose QoS we can match
            self._subscribe(topic, msgtypes, pubs)

    def _subscribe(self, topic: str, msgtypes: list[str], pubs: list) -> None:
        msgtype = msgtypes[0]
        if len(msgtypes) > 1:
            self.get_logger().warning(f"{topic} carries several types {msgtypes}; recording {msgtype}")
        try:
            cls = import_msg_class(msgtype)
        except (ImportError, ValueError) as e:
            self.skipped[topic] = f"{msgtype}: {e}"
            self.get_logger().error(f"cannot record {topic}: {e}")
            self.bag_custom()
            return
        try:
            msgdef, rihs01 = self.types.definition(msgtype)
        except DefinitionError as e:
            msgdef, rihs01 = "", next((str(x.topic_type_hash) for x in pubs if x.topic_type_hash), "")
            rihs01 = rihs01 if rihs01.startswith("RIHS01_") else ""
            self.raw_topics.append({"topic": topic, "type": msgtype, "reason": str(e)})
            self.get_logger().warning(f"recording {topic} raw (no decodable definition): {e}")
            self.bag_custom()
        profiles = [x.qos_profile for x in pubs]
        spec = TopicSpec(topic, msgtype, msgdef, rihs01, [offered_qos(q) for q in profiles])
        self.queue.put(("topic", spec))  # before any message of it: the queue is FIFO
        self.received[topic] = 0
        qos = subscription_qos(profiles, self.params["queue_depth"])

        def on_message(data: bytes, info: dict) -> None:
            with self._inflight_lock:
                self._inflight += 1
            try:
                self._accept(topic, data, info)
                # Take whatever else is already queued on this subscription in the same callback: one
                # executor wake-up per burst instead of per message, so a recorder that fell behind
                # catches up quickly.
                for _ in range(256):
                    if (taken := self._take(topic)) is None:
                        return
                    self._accept(topic, *taken)
            finally:
                with self._inflight_lock:
                    self._inflight -= 1

        self._classes[topic] = cls
        sub = self.create_subscription(cls, topic, on_message, qos, raw=True)
        self.subs[topic] = sub
        kind = "best effort" if qos.reliability == ReliabilityPolicy.BEST_EFFORT else "reliable"
        self.get_logger().info(f"recording {topic} [{msgtype}] ({kind}, {len(pubs)} publisher(s))")

    def bag_custom(self) -> None:
        self.queue.put(("custom", {CUSTOM_RAW: json.dumps(self.raw_topics),
                                   CUSTOM_SKIPPED: json.dumps([{"topic": t, "reason": r}
                                                               for t, r in self.skipped.items()])}))

    # writing ------------------------------------------------------------------------------------------
    def _write_loop(self) -> None:
        split_bytes = self.params["split_size_mb"] * 1e6
        split_ns = self.params["split_duration_s"] * 1e9
        while True:
            item = self.queue.get()
            if item is _STOP:  # the storage is closed on the thread that opened it (sqlite3 requires it)
                if self.write_error is None:
                    try:
                        self.bag.close()
                    except Exception as e:  # noqa: BLE001
                        self.write_error = e
                return
            if self.write_error is not None:
                continue  # keep draining so callbacks never block; the error is reported at close
            try:
                if item[0] == "topic":
                    self.bag.add_topic(item[1])
                elif item[0] == "custom":
                    self.bag.custom.update(item[1])
                else:
                    topic, t_ns, data = item
                    if self.bag.part_start_ns is not None and (
                            (split_bytes and self.bag.part_bytes >= split_bytes)
                            or (split_ns and t_ns - self.bag.part_start_ns >= split_ns)):
                        self.bag.split()
                    self.bag.write(topic, t_ns, data)
            except Exception as e:  # noqa: BLE001 - a full disk must not kill the node silently
                self.write_error = e
                self.get_logger().error(f"writing {self.bag.path} failed: {e}")

    def close(self) -> None:
        """Drain the queue and close the bag (called by main_for on SIGINT/SIGTERM)."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + 2.0  # a callback still running may hold a message it took
        while self._inflight and time.monotonic() < deadline:
            time.sleep(0.005)
        # Whatever path led here (the drain after a signal, a second signal that cut the drain short, a stop
        # without a signal): what the subscriptions still hold from before the stop goes into the bag too.
        if self._stop_ns is None:
            self._stop_ns = time.time_ns()
        self._sweep()
        for sub in list(self.subs.values()):  # nothing new enters the queue from here on
            self.destroy_subscription(sub)
        self.queue.put(_STOP)
        self.writer_thread.join()
        total = sum(self.received.values())
        msg = (f"closed {self.bag.path}: received {total}, wrote {self.bag.total_messages} messages on "
               f"{len(self.received)} topics in {len(self.bag.parts)} file(s)")
        if self.swept:
            msg += f"; {self.swept} of them taken from the subscriptions' queues after the stop signal"
        if self.raw_topics:
            msg += f"; raw (undecodable): {[r['topic'] for r in self.raw_topics]}"
        if self.skipped:
            msg += f"; not recordable: {sorted(self.skipped)}"
        # The context is already shut down here, so print instead of logging through /rosout.
        if self.write_error is not None:
            print(f"[ERROR] [recorder]: {msg}; WRITE ERROR: {self.write_error}", file=sys.stderr, flush=True)
        else:
            print(f"[INFO] [recorder]: {msg}", flush=True)


def main() -> None:
    main_for(RecorderNode)  # callbacks only enqueue; the writer thread writes
