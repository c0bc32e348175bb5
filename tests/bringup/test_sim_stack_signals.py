"""bringup_scripts/sim_stack.sh --record returns only after every process it started has exited and the bag is
closed, whichever way it is stopped: a signal to the whole process group (as `timeout` sends SIGTERM, as Ctrl-C
in a terminal sends SIGINT, once or twice) or to the script alone (twice: a second one while it stops). The
moment it returns, the bag opens with the rosbags reader and with an independent MCAP reader (the `mcap`
package, tests/telemetry/independent_mcap.py), both see the same messages, the recorder wrote every message it
received, and the executor's states run up to the stop."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from tests.support.ros_helpers import ROOT, child_pids
from tests.support.stack import STANDIN
from tests.telemetry.independent_mcap import read_mcap_bag

SCRIPT = ROOT / "bringup_scripts" / "sim_stack.sh"


@pytest.mark.integration
@pytest.mark.parametrize(("to", "sig", "times"), [("group", signal.SIGTERM, 1), ("group", signal.SIGINT, 2),
                                                  ("script", signal.SIGTERM, 2)],
                         ids=["group-SIGTERM", "group-SIGINT-twice", "script-SIGTERM-twice"])
def test_sim_stack_returns_with_every_process_gone_and_the_bag_closed(tmp_path: Path, to: str, sig: int,
                                                                      times: int) -> None:
    import domain_coordinator

    with domain_coordinator.domain_id() as dom:
        env = dict(os.environ, ROS_DOMAIN_ID=str(dom))
        args = [str(SCRIPT), "--logs", str(tmp_path), "--record", str(tmp_path / "bags"), "--mode", "overlap",
                "--sim-param", "image_size:=64", "--sim-param", "cameras:=[external,left_wrist]",
                "--planner-param", STANDIN, "--executor-param", STANDIN]
        # its own process group, SIGINT not ignored (a suite run as a background job inherits it ignored)
        proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            deadline = time.monotonic() + 90
            exe_log, rec_log = tmp_path / "executor.log", tmp_path / "record.log"
            sensors = ("recording /joint_states ", "recording /camera/external/image_raw ")

            def running() -> bool:  # a plan executed, and the recorder subscribed to the sensors (on a loaded
                # machine their discovery has taken seconds longer than the executor's topics)
                rec = rec_log.read_text(errors="replace") if rec_log.exists() else ""
                return exe_log.exists() and "plan 1" in exe_log.read_text(errors="replace") and \
                    all(s in rec for s in sensors)

            while time.monotonic() < deadline and proc.poll() is None and not running():
                time.sleep(0.2)
            assert proc.poll() is None, proc.stdout.read()
            assert running(), rec_log.read_text(errors="replace") if rec_log.exists() else "no record.log"
            time.sleep(1.5)
            kids = child_pids(proc.pid, recursive=True)
            assert len(kids) >= 4, kids  # sim bridge, recorder, planner, executor
            t_signal = time.time()
            for i in range(times):
                if i:
                    time.sleep(0.3)
                if to == "group":
                    os.killpg(proc.pid, sig)
                else:
                    proc.send_signal(sig)
            out, _ = proc.communicate(timeout=90)
            t_return = time.time()
            alive = [k for k in kids if Path(f"/proc/{k}").exists()]
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    # the moment it returned: every process gone, the bag readable by both readers
    (bag,) = (tmp_path / "bags").iterdir()
    with Reader(bag) as r:
        by_rosbags = {c.topic: c.msgcount for c in r.connections}
        states = [t for c, t, _ in r.messages() if c.topic == "/wayvla/executor_state"]
    by_mcap = read_mcap_bag(bag)
    print(f"returned {t_return - t_signal:.1f} s after the first signal; {sum(by_rosbags.values())} messages")
    assert proc.returncode == 0 and "sim_stack: stopped" in out, out
    assert not alive, f"processes left running after the script returned: {alive}"
    log = (tmp_path / "record.log").read_text(errors="replace")
    m = re.search(r"received (\d+), wrote (\d+) messages", log)
    assert m and int(m.group(1)) == int(m.group(2)) == sum(by_rosbags.values()), log
    assert {t: len(v) for t, v in by_mcap.items()} == {t: n for t, n in by_rosbags.items() if n}
    assert by_rosbags.get("/camera/external/image_raw", 0) > 0 and by_rosbags.get("/joint_states", 0) > 0
    assert not [p for p in bag.iterdir() if p.is_dir()], "a split left in its scratch directory"
    # the recorder recorded the stack up to the stop: the executor's last state is from just before the signal
    assert t_signal - 0.5 < states[-1] / 1e9 < t_return, (states[-1] / 1e9 - t_signal, out)
