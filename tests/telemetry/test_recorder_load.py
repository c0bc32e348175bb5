"""The recorder loses nothing at 500 Hz joint states + three 30 Hz 224x224 image streams (14 MB/s) while a second
process keeps both cores busy (bench/recorder.py's load: two threads hashing in a loop) and the recorder itself is
stopped for 200 ms every 2 s (SIGSTOP: a recorder swapped out or under a debugger), with mcap and with sqlite3,
over the stack's transport as env.sh sets it up. The bound (docs/reliability.md): the UDP socket buffers absorb a
stall of ~0.5 s of this stream (0.8 s lost messages, bench/recorder.py --stall-ms); Fast DDS's shared-memory
transport, the one before, lost ~90 messages in 10 s at 100 ms stalls (its writer's 512 KB segment holds 3 frames)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from tests.support.ros_helpers import ROOT

SECONDS, STALL_S, EVERY_S = 15.0, 0.2, 2.0


def _bench():
    spec = importlib.util.spec_from_file_location("bench_recorder", ROOT / "bench" / "recorder.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.integration
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_no_message_lost_under_load_and_stalls(tmp_path: Path, storage: str) -> None:
    import domain_coordinator

    bench = _bench()
    with domain_coordinator.domain_id() as domain:
        r = bench.run_once(SECONDS, storage, domain, tmp_path / "run", None, load_threads=2, stall_s=STALL_S,
                           stall_every_s=EVERY_S)
    assert r["published"] >= 0.95 * SECONDS * (500 + 3 * 30), r
    assert r["lost"] == 0, f"{storage}: lost {r['lost_per_topic']} of {r['published']}"
