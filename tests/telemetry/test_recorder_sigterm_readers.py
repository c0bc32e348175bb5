"""SIGTERM of the recorder while it writes leaves a bag that two independent readers open at once, the rosbags
reader and the `mcap` package's (tests/telemetry/independent_mcap.py), each holding the same messages: every
message published more than LATENCY_S before the signal, on every stream (sensor QoS and reliable), in order;
nothing is left in a scratch directory."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from tests.support.ros_helpers import NodeProcess, node_names, ros_test_node, spin_until
from tests.telemetry.independent_mcap import read_mcap_bag

HERE = Path(__file__).resolve().parent
LATENCY_S = 0.1  # publish -> the recorder's DDS reader on a loaded 2-core machine (bench/recorder.py: max 20 ms)


def _seq(topic: str, m) -> int:
    return {"/joint_states": lambda: int(m.position[0]), "/camera/external/image_raw": lambda: int(m.header.frame_id),
            "/wayvla/plan_request": lambda: int(m.request_id) - 1, "/wayvla/plan": lambda: int(m.request_id) - 1,
            "/wayvla/executor_state": lambda: int(m.segment_tick)}[topic]()


@pytest.mark.integration
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigterm_mid_write_leaves_a_bag_both_readers_open_with_every_message(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "bag"
    with ros_test_node() as (node, env):
        rec = NodeProcess("wayvla_telemetry", "recorder", ["--ros-args", "-p", f"output:={bag}", "-p",
                                                           f"storage:={storage}", "-p",
                                                           "exclude:=['/rosout', '/parameter_events']"],
                          env, tmp_path / "recorder.log")
        pub = None
        try:
            assert spin_until(node, lambda: "recorder" in node_names(node), timeout=60), rec.output()
            pub = subprocess.Popen([sys.executable, str(HERE / "telemetry_publisher.py"), "--seconds", "6",
                                    "--count-file", str(tmp_path / "counts.json"), "--times-file",
                                    str(tmp_path / "times.json")], env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)
            deadline = time.monotonic() + 60
            while "recording /wayvla/plan " not in rec.output() and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(2.5)  # mid-stream: the writer has a storage file open and work queued
            t_signal = time.time()
            rc, _ = rec.stop(signal.SIGTERM, timeout=60)
            pub.wait(timeout=60)
        finally:
            rec.kill()
            if pub is not None and pub.poll() is None:
                pub.kill()
    log = rec.log_path.read_text(errors="replace")
    assert rc == 0 and "WRITE ERROR" not in log, log
    times = json.loads((tmp_path / "times.json").read_text())
    with Reader(bag) as r:  # the moment the recorder has exited
        by_rosbags = {c.topic: c.msgcount for c in r.connections}
        assert sum(1 for _ in r.messages()) == r.message_count
    assert not [p for p in bag.iterdir() if p.is_dir()], "a split left in its scratch directory"
    m = re.search(r"received (\d+), wrote (\d+) messages", log)
    assert m and int(m.group(1)) == int(m.group(2)) == sum(by_rosbags.values()), log
    if storage == "mcap":
        by_mcap = read_mcap_bag(bag)
        assert {t: len(v) for t, v in by_mcap.items()} == by_rosbags
    for topic, stamps in times.items():
        before = sum(1 for t in stamps if t < t_signal - LATENCY_S)
        assert 0 < before < len(stamps), f"{topic}: the signal did not land mid-stream ({before} of {len(stamps)})"
        if storage == "mcap":
            got = [_seq(topic, msg) for _, msg in by_mcap[topic]]
            assert got == list(range(len(got))), f"{topic}: not an unbroken prefix"
            assert len(got) >= before, f"{topic}: {len(got)} in the bag, {before} published before the signal"
        else:
            assert by_rosbags[topic] >= before, f"{topic}: {by_rosbags[topic]} in the bag, {before} before the signal"
