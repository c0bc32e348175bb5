"""Bad recorder parameters and bad player paths end the process with exit code 2 and a message that says why."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.support.ros_helpers import ROS2_RUN


@pytest.mark.parametrize(("args", "words"), [
    (["-p", "exclude:=['/ok', '(unclosed']"], "parameter 'exclude'"),
    (["-p", "storage:=rosbag1"], "parameter 'storage'"),
    (["-p", "split_size_mb:=-1.0"], "split_size_mb"),
], ids=["regex", "storage", "split"])
def test_bad_parameter_exits_2(args: list[str], words: str) -> None:
    out = subprocess.run([str(ROS2_RUN), "wayvla_telemetry", "recorder", "--ros-args", *args], capture_output=True,
                         text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert out.returncode == 2, out.stdout + out.stderr
    assert words in out.stdout + out.stderr


def test_existing_output_is_never_overwritten(tmp_path: Path) -> None:
    (tmp_path / "bag").mkdir()
    out = subprocess.run([str(ROS2_RUN), "wayvla_telemetry", "recorder", "--ros-args", "-p",
                          f"output:={tmp_path / 'bag'}"], capture_output=True, text=True, timeout=120,
                         stdin=subprocess.DEVNULL)
    assert out.returncode == 2 and "exists already" in out.stdout + out.stderr, out.stdout + out.stderr


def test_player_on_a_non_bag_exits_2_with_the_reason(tmp_path: Path) -> None:
    out = subprocess.run([str(ROS2_RUN), "wayvla_telemetry", "player", str(tmp_path)], capture_output=True,
                         text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"player: error: {tmp_path}: not a rosbag2 bag" in out.stderr and "Traceback" not in out.stderr
