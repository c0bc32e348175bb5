"""Types the recorder cannot fully handle are not fatal: with no installed definition a topic is recorded
raw (every message, bytes as received) and named in the log and the bag metadata; with no importable
message class it is skipped and reported, and every other topic is still recorded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader
from ruamel.yaml import YAML

from tests.support.ros_helpers import NodeProcess, node_names, ros_test_node, spin_until
from wayvla_telemetry.cli import main as cli

HERE = Path(__file__).resolve().parent
OURS = {"/wayvla/plan_request", "/wayvla/plan", "/wayvla/executor_state"}


def _without(env: dict, var: str, part: str) -> dict:
    return dict(env, **{var: os.pathsep.join(p for p in env[var].split(os.pathsep) if part not in p)})


def _custom(bag: Path) -> dict:
    meta = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {k: json.loads(v) for k, v in (meta["custom_data"] or {}).items()}


@pytest.mark.integration
def test_missing_definitions_are_recorded_raw_and_missing_classes_reported(tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture) -> None:
    raw_bag, skip_bag = tmp_path / "raw", tmp_path / "skip"
    args = ["-p", "exclude:=['/rosout', '/parameter_events']"]
    with ros_test_node() as (node, env):
        # A: wayvla_msgs' share/ is not on the ament index (no .msg files), its Python classes are.
        a = NodeProcess("wayvla_telemetry", "recorder", ["--ros-args", "-p", f"output:={raw_bag}", *args],
                        _without(env, "AMENT_PREFIX_PATH", "install/wayvla_msgs"), tmp_path / "a.log")
        # B: the wayvla_msgs Python package is not importable at all.
        b = NodeProcess("wayvla_telemetry", "recorder", ["--ros-args", "-r", "__node:=recorder_b", "-p",
                                                         f"output:={skip_bag}", *args],
                        _without(env, "PYTHONPATH", "install/wayvla_msgs"), tmp_path / "b.log")
        try:
            assert spin_until(node, lambda: {"recorder", "recorder_b"} <= node_names(node), timeout=60), a.output()
            pub = subprocess.run([sys.executable, str(HERE / "telemetry_publisher.py"), "--seconds", "1.5",
                                  "--wait-sensor-subscribers", "2", "--count-file", str(tmp_path / "counts.json")],
                                 env=env, capture_output=True, text=True, timeout=90)
            assert pub.returncode == 0, pub.stdout + pub.stderr
            rc_a, _ = a.stop(signal.SIGINT)
            rc_b, _ = b.stop(signal.SIGINT)
        finally:
            a.kill()
            b.kill()
    log_a, log_b = a.log_path.read_text(), b.log_path.read_text()
    assert rc_a == 0 and rc_b == 0, log_a + log_b
    counts = json.loads((tmp_path / "counts.json").read_text())

    # A: all five topics, ours stored raw with no definition, every message present.
    assert {r["topic"] for r in _custom(raw_bag)["wayvla.raw_topics"]} == OURS
    assert "recording /wayvla/plan raw" in log_a and "raw (undecodable)" in log_a
    with Reader(raw_bag) as r:
        n = {c.topic: c.msgcount for c in r.connections}
        assert {c.topic for c in r.connections if not c.msgdef.data} == OURS
    assert n == counts, log_a
    # The report still reads them (installed definitions here) and says they were recorded raw.
    assert cli(["report", str(raw_bag), "--summary"]) == 0
    assert "recorded raw" in capsys.readouterr().out

    # B: ours skipped and reported; the standard topics are recorded completely.
    assert {r["topic"] for r in _custom(skip_bag)["wayvla.unrecordable_topics"]} == OURS
    assert "not recordable" in log_b
    with Reader(skip_bag) as r:
        n = {c.topic: c.msgcount for c in r.connections}
    assert n == {t: counts[t] for t in ("/joint_states", "/camera/external/image_raw")}, log_b
