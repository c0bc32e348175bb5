"""bringup_scripts/sim_stack.sh: starts sim bridge, planner and executor (separate or co-located), resets the
task, runs, and stops every process it started on SIGINT (Ctrl-C)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.support.ros_helpers import ROOT, child_pids

SCRIPT = ROOT / "bringup_scripts" / "sim_stack.sh"


@pytest.mark.integration
@pytest.mark.parametrize("colocated", [False, True], ids=["separate", "colocated"])
def test_sim_stack_runs_the_task_and_stops_everything_on_ctrl_c(tmp_path: Path, colocated: bool) -> None:
    import domain_coordinator

    with domain_coordinator.domain_id() as dom:
        env = dict(os.environ, ROS_DOMAIN_ID=str(dom))
        args = [str(SCRIPT), "--logs", str(tmp_path), "--task", "pepper_swap", "--seed", "3", "--mode", "overlap",
                "--sim-param", "image_size:=64"] + (["--colocated"] if colocated else [])
        # Ctrl-C as a terminal delivers it: a suite started as a background job of a non-interactive shell
        # inherits SIGINT ignored, and bash cannot trap a signal that was ignored when it started
        proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            deadline = time.monotonic() + 120
            exe_log = tmp_path / ("colocated.log" if colocated else "executor.log")
            while time.monotonic() < deadline and proc.poll() is None:
                if exe_log.exists() and exe_log.read_text(errors="replace").count("plan ") >= 3:
                    break
                time.sleep(0.5)
            assert proc.poll() is None, proc.stdout.read()
            kids = child_pids(proc.pid, recursive=True)
            assert len(kids) >= (2 if colocated else 3)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, out
    assert "pepper_swap seed 3" in out and "sim_stack: stopped" in out
    assert not [k for k in kids if Path(f"/proc/{k}").exists()], "processes left running after Ctrl-C"
    log = exe_log.read_text(errors="replace")
    assert "replan_mode=overlap" in log and log.count("plan ") >= 3
