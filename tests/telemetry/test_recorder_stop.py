"""A stop signal loses nothing that was received before it, even when the recorder's executor has not
taken those messages yet (a loaded machine: the DDS queue holds them, no callback ran)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from tests.support.ros_helpers import ros_test_node

HERE = Path(__file__).resolve().parent


@pytest.mark.integration
# signal: the drain takes them; twice: a second signal cuts the drain short, close() still takes them; none: a
# close without any signal (the executor ended otherwise) takes them too
@pytest.mark.parametrize("how", ["signal", "twice", "none"])
def test_messages_still_queued_at_the_stop_signal_are_written(tmp_path: Path, how: str) -> None:
    bag = tmp_path / "bag"
    with ros_test_node() as (_, env):
        run = subprocess.run([sys.executable, str(HERE / "starved_recorder.py"), str(bag), "40", how], env=env,
                             capture_output=True, text=True, timeout=90)
    assert run.returncode == 0, run.stdout + run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["stopped"], run.stdout + run.stderr
    assert result["received"] == 40, run.stdout + run.stderr
    assert "taken from the subscriptions' queues after the stop signal" in run.stdout + run.stderr
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as r:
        seqs = [store.deserialize_cdr(raw, c.msgtype).position[0] for c, _, raw in r.messages()]
    assert seqs == [float(i) for i in range(40)]  # all of them, in order
