"""The player, started as a real process, republishes a bag with its original relative timing: a
downstream node receives the same messages in the same order, each within a few ms of the recorded
spacing; with --rate the spacing scales; with --clock the bag time is published on /clock."""

from __future__ import annotations

import re
import statistics
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from tests.support.ros_helpers import NodeProcess, ros_test_node, spin_until
from wayvla_msgs.msg import PlanRequest
from wayvla_ros.qos import RELIABLE, SENSOR
from wayvla_telemetry.recorder import offered_qos
from wayvla_telemetry.typestore import Types

T0 = 1_800_000_000 * 10**9
# Irregular gaps (ms) so a player that ignores timing, or drifts, cannot pass.
GAPS_MS = [20, 50, 5, 100, 33, 33, 33, 70, 10, 40] * 3


def _write_bag(path: Path) -> tuple[list[int], list[int]]:
    st = Types().store
    JS, PR = st.types["sensor_msgs/msg/JointState"], st.types["wayvla_msgs/msg/PlanRequest"]
    Hdr, Time = st.types["std_msgs/msg/Header"], st.types["builtin_interfaces/msg/Time"]
    times, kinds, t = [], [], T0
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        # offered QoS as the recorder stores it: the player publishes with it
        js = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=st,
                              offered_qos_profiles=[offered_qos(SENSOR)])
        pr = w.add_connection("/wayvla/plan_request", "wayvla_msgs/msg/PlanRequest", typestore=st,
                              offered_qos_profiles=[offered_qos(RELIABLE)])
        for i, gap in enumerate([0, *GAPS_MS]):
            t += gap * 1_000_000
            hdr = Hdr(stamp=Time(sec=0, nanosec=0), frame_id=str(i))
            if i % 4 == 3:
                w.write(pr, t, st.serialize_cdr(PR(header=hdr, request_id=i, instruction=f"r{i}"), PR.__msgtype__))
            else:
                m = JS(header=hdr, name=["a"], position=np.array([float(i)]), velocity=np.zeros(0), effort=np.zeros(0))
                w.write(js, t, st.serialize_cdr(m, JS.__msgtype__))
            times.append(t)
            kinds.append(i)
    return times, kinds


def _play(tmp: Path, args: list[str]) -> tuple[list[tuple[int, int]], list[int], list[int], str]:
    """Play the bag; returns ([(seq, receive ns)] in arrival order, bag times, /clock ns)."""
    bag = tmp / "bag"
    times, _ = _write_bag(bag)
    got: list[tuple[int, int]] = []
    clock: list[int] = []
    with ros_test_node() as (node, env):
        node.create_subscription(JointState, "/joint_states",
                                 lambda m, info: got.append((int(m.header.frame_id), info["received_timestamp"])),
                                 SENSOR)
        node.create_subscription(PlanRequest, "/wayvla/plan_request",
                                 lambda m, info: got.append((int(m.header.frame_id), info["received_timestamp"])),
                                 RELIABLE)
        node.create_subscription(Clock, "/clock", lambda m: clock.append(m.clock.sec * 10**9 + m.clock.nanosec), 10)
        proc = NodeProcess("wayvla_telemetry", "player", [str(bag), "--wait-subscribers", "1", "--delay", "0.5", *args],
                           env, tmp / "player.log")
        qos: dict[str, str] = {}

        def done() -> bool:  # also note the QoS the player's publishers offer, while they exist
            for t in ("/joint_states", "/wayvla/plan_request"):
                for info in node.get_publishers_info_by_topic(t):
                    qos[t] = info.qos_profile.reliability.name
            return proc.proc.poll() is not None

        try:
            assert spin_until(node, done, timeout=60), proc.output()
            spin_until(node, lambda: False, timeout=0.3)
        finally:
            proc.kill()
        assert proc.proc.returncode == 0, proc.log_path.read_text()
    # in order of arrival at the DDS reader
    if "--topics" not in args:
        assert qos == {"/joint_states": "BEST_EFFORT", "/wayvla/plan_request": "RELIABLE"}  # as recorded
    return sorted(got, key=lambda x: x[1]), times, clock, proc.log_path.read_text()


def _timing_errors_ms(got: list[tuple[int, int]], times: list[int], rate: float) -> list[float]:
    """Per message: |arrival - recorded time / rate| in ms, after removing the common start offset."""
    off = [(r - times[s] / rate) / 1e6 for s, r in got]
    m = statistics.median(off)
    return sorted(abs(o - m) for o in off)


def _assert_timing(got: list[tuple[int, int]], times: list[int], rate: float, log: str) -> None:
    # The player's own publish times: a few ms of the bag's timing for most messages. The tail allows for
    # CPU contention: with load average 8-12 on the 2 shared cores here, p90 reached ~45 ms.
    m = re.search(r"median ([\d.]+) ms, p75 ([\d.]+) ms, p90 ([\d.]+) ms, max ([\d.]+) ms", log)
    assert m, log
    median, p75, _, worst = map(float, m.groups())
    assert median < 3.0 and p75 < 10.0 and worst < 150.0, log
    # As received downstream (two more processes, DDS, and 2 CPU cores shared with other jobs, where any
    # process can be descheduled for tens of ms): most within a few ms. A player ignoring timing is off by
    # hundreds of ms.
    err = _timing_errors_ms(got, times, rate)
    assert statistics.median(err) < 5.0 and err[int(0.7 * len(err))] < 15.0 and err[-1] < 250, f"errors (ms): {err}"


@pytest.mark.integration
def test_player_keeps_order_and_timing_and_publishes_clock(tmp_path: Path) -> None:
    got, times, clock, log = _play(tmp_path, ["--clock", "200"])
    assert [s for s, _ in got] == list(range(len(times)))  # every message, in the recorded order
    _assert_timing(got, times, 1.0, log)
    assert clock and clock == sorted(clock), "the /clock stream goes forwards"
    assert times[0] <= clock[0] and clock[-1] == times[-1]  # bag time, ending at the last message's stamp
    assert len(clock) > (times[-1] - times[0]) / 1e9 * 100  # ticks between messages too, not only at them


@pytest.mark.integration
def test_player_rate_scales_the_spacing_and_topics_filter(tmp_path: Path) -> None:
    got, times, _, log = _play(tmp_path, ["--rate", "2.0", "--topics", "/joint_states"])
    seqs = [s for s, _ in got]
    assert seqs == [i for i in range(len(times)) if i % 4 != 3]  # only the chosen topic
    _assert_timing(got, times, 2.0, log)  # played at rate 1 these would be off by up to 0.6 s


@pytest.mark.integration
def test_player_loop_replays_until_stopped(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    times, _ = _write_bag(bag)
    got: list[int] = []
    with ros_test_node() as (node, env):
        node.create_subscription(PlanRequest, "/wayvla/plan_request", lambda m: got.append(int(m.request_id)),
                                 RELIABLE)
        proc = NodeProcess("wayvla_telemetry", "player", [str(bag), "--loop", "--rate", "4", "--topics",
                                                          "/wayvla/plan_request", "--wait-subscribers", "1",
                                                          "--delay", "0.3"], env, tmp_path / "player.log")
        try:
            once = [i for i in range(len(times)) if i % 4 == 3]
            assert spin_until(node, lambda: len(got) >= 3 * len(once), timeout=60), proc.output()
            rc, _ = proc.stop()
        finally:
            proc.kill()
    assert rc == 0, proc.log_path.read_text()
    assert got[: 3 * len(once)] == once * 3  # the same sequence, pass after pass
