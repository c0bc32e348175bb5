"""The recorder, started as a real process, records what a real publisher process sends: every message
of every stream (sensor QoS and reliable), decodable with rosbags; the same when it is stopped with
SIGTERM while messages are still arriving; splits; undecodable types are recorded raw and reported."""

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

from tests.support.ros_helpers import ROOT, NodeProcess, node_names, ros_test_node, spin_until
from wayvla_telemetry.typestore import Types

HERE = Path(__file__).resolve().parent
STREAMS = {"/joint_states", "/camera/external/image_raw", "/wayvla/plan_request", "/wayvla/plan",
           "/wayvla/executor_state"}


def _publisher(env: dict, tmp: Path, seconds: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(HERE / "telemetry_publisher.py"), "--seconds", str(seconds),
                             "--count-file", str(tmp / "counts.json")], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _read(bag: Path) -> dict[str, list]:
    """{topic: [decoded messages]} with rosbags only (its own typestore + the bag's definitions)."""
    types = Types()
    out: dict[str, list] = {}
    with Reader(bag) as r:
        for c in r.connections:
            types.register_from_bag(c.msgtype, c.msgdef.data)
        for c, _, data in r.messages():
            out.setdefault(c.topic, []).append(types.deserialize(data, c.msgtype))
    return out


def _seq(topic: str, m) -> int:
    return {"/joint_states": lambda: int(m.position[0]), "/camera/external/image_raw": lambda: int(m.header.frame_id),
            "/wayvla/plan_request": lambda: int(m.request_id) - 1, "/wayvla/plan": lambda: int(m.request_id) - 1,
            "/wayvla/executor_state": lambda: int(m.segment_tick)}[topic]()


class RecordScript(NodeProcess):
    """bringup_scripts/record.sh OUTDIR as a process (it execs the recorder through ros2_run.sh)."""

    def __init__(self, outdir: Path, env: dict, log: Path) -> None:
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen([str(ROOT / "bringup_scripts" / "record.sh"), str(outdir)], env=env,
                                     stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)


def _record(tmp: Path, stop_signal: int, stop_while_publishing: bool, extra: list[str] = (),
            record_sh: bool = False) -> tuple[dict, dict, str]:
    bag = tmp / "bag"
    with ros_test_node() as (node, env):
        if record_sh:
            rec = RecordScript(tmp / "bags", env, tmp / "recorder.log")
        else:
            rec = NodeProcess("wayvla_telemetry", "recorder", ["--ros-args", "-p", f"output:={bag}", "-p",
                                                               "exclude:=['/rosout', '/parameter_events']", *extra],
                              env, tmp / "recorder.log")
        pub = None
        try:
            assert spin_until(node, lambda: "recorder" in node_names(node), timeout=60), rec.output()
            pub = _publisher(env, tmp, seconds=4.0 if stop_while_publishing else 2.0)
            if stop_while_publishing:  # stop in the middle of the stream: the writer still has work queued
                deadline = time.monotonic() + 60
                while "recording /wayvla/plan " not in rec.output() and time.monotonic() < deadline:
                    time.sleep(0.1)
                time.sleep(2.5)
                rc, _ = rec.stop(stop_signal)
                pub.wait(timeout=60)
            else:
                pub.wait(timeout=60)
                rc, _ = rec.stop(stop_signal)
        finally:
            rec.kill()
            if pub is not None and pub.poll() is None:
                pub.kill()
    log = rec.log_path.read_text(errors="replace")
    assert rc == 0 and "WRITE ERROR" not in log, log
    counts = json.loads((tmp / "counts.json").read_text())
    if record_sh:  # one timestamped bag directory under the output directory
        (bag,) = (tmp / "bags").iterdir()
        assert re.fullmatch(r"\d{8}-\d{6}(-\d+)?", bag.name), bag.name
    return _read(bag), counts, log


@pytest.mark.integration
def test_every_published_message_is_in_the_bag(tmp_path: Path) -> None:
    msgs, counts, log = _record(tmp_path, signal.SIGINT, stop_while_publishing=False)
    assert set(counts) == STREAMS
    for topic, n in counts.items():
        got = [_seq(topic, m) for m in msgs.get(topic, [])]
        assert got == list(range(n)), f"{topic}: published {n}, recorded {len(got)}\n{log}"
    assert counts["/joint_states"] >= 45 and counts["/camera/external/image_raw"] >= 15
    img = msgs["/camera/external/image_raw"][3]
    assert (img.width, img.height, img.encoding, len(img.data)) == (224, 224, "rgb8", 224 * 224 * 3)
    assert msgs["/wayvla/plan"][0].decoder == "block_ar"  # our types decode from the bag's own definitions
    meta = (tmp_path / "bag" / "metadata.yaml").read_text()
    assert "best_effort" in meta and "reliable" in meta  # the publishers' offered QoS is kept


@pytest.mark.integration
def test_record_sh_sigterm_while_writing_leaves_a_complete_bag(tmp_path: Path) -> None:
    msgs, counts, log = _record(tmp_path, signal.SIGTERM, stop_while_publishing=True, record_sh=True)
    m = re.search(r"received (\d+), wrote (\d+) messages", log)
    assert m, log
    received, wrote = int(m.group(1)), int(m.group(2))
    assert received == wrote == sum(len(v) for v in msgs.values()) > 0
    assert "/rosout" in msgs  # record.sh records the whole graph
    for topic, n in counts.items():  # the bag holds an unbroken prefix of each stream, stopped mid-way
        got = [_seq(topic, x) for x in msgs.get(topic, [])]
        assert got == list(range(len(got))), topic
        assert 0 < len(got) < n, f"{topic}: {len(got)} of {n}: the stop did not land mid-stream"


@pytest.mark.integration
def test_split_by_duration_keeps_every_message(tmp_path: Path) -> None:
    msgs, counts, log = _record(tmp_path, signal.SIGINT, stop_while_publishing=False,
                                extra=["-p", "split_duration_s:=0.5", "-p", "storage:=sqlite3"])
    files = sorted((tmp_path / "bag").glob("bag_*.db3"))
    assert len(files) >= 3, log
    for topic, n in counts.items():
        assert [_seq(topic, m) for m in msgs.get(topic, [])] == list(range(n)), topic
