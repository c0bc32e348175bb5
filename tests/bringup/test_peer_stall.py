"""The control loop never blocks on a peer: the whole stack (bringup_scripts/sim_stack.sh --record: sim bridge,
recorder, planner, executor, each its own process, on the DDS profile env.sh loads) runs while the test SIGSTOPs
each other process, sim bridge, planner and recorder, 20 times each (0.3-1 s, one at a time) with the arms
moving. The executor must publish its state and its commands throughout (its own tick stamps never more than
150 ms apart: a blocked publish shows as a jump of up to 1 s, as Fast DDS's shared-memory transport did) and
hold within its bound every time the sim stops (stale_joint_states within stale_joint_state_s + 3 ticks of the
stop). Then SIGINT stops the script, which returns with the bag closed."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState

from tests.support.ros_helpers import ROOT, child_pids, ros_test_node
from tests.support.stack import DEEP, STANDIN
from wayvla_msgs.msg import ExecutorState
from wayvla_ros.convert import seconds_from_stamp

SCRIPT = ROOT / "bringup_scripts" / "sim_stack.sh"
STOPS = 20  # per process
DURATIONS = (0.3, 0.4, 0.6, 1.0)  # s, in turn
MAX_GAP_S = 0.15  # between two of the executor's consecutive tick stamps
STALE_S, TICK = 0.1, 1 / 30
HOLD_BOUND_S = STALE_S + 3 * TICK
TARGETS = ("sim_bridge", "planner", "recorder")


def _pids(script_pid: int) -> dict[str, int]:
    """The stack's node processes, by the executable each runs (sim_stack.sh starts them through exec)."""
    found = {}
    for pid in child_pids(script_pid, recursive=True):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        for name in (*TARGETS, "executor"):
            if any(Path(a.decode(errors="replace")).name == name for a in cmd[:3]):
                found[name] = pid
    return found


@pytest.mark.integration
# wall-clock behaviour of five processes on a shared 2-core machine: a neighbour's burst can starve a tick past the
# bound once in a while (one 245 ms pause in 4 runs at load 13); one rerun tells that from a blocking transport, which
# paused the executor in every run (1,055 and 285 ms)
@pytest.mark.flaky(reruns=1)
def test_stopping_any_peer_never_pauses_the_executor(tmp_path: Path) -> None:
    states: list[tuple[float, str, str]] = []  # (tick stamp s, phase, hold_reason)
    commands: list[float] = []  # tick stamps
    with ros_test_node() as (node, env):
        node.create_subscription(ExecutorState, "/wayvla/executor_state",
                                 lambda m: states.append((seconds_from_stamp(m.header.stamp), m.phase, m.hold_reason)),
                                 DEEP)
        node.create_subscription(JointState, "/wayvla/joint_command",
                                 lambda m: commands.append(seconds_from_stamp(m.header.stamp)), DEEP)
        exe = SingleThreadedExecutor(context=node.context)
        exe.add_node(node)
        done = threading.Event()

        def spin() -> None:  # states arrive while the main thread sleeps through the stops
            while not done.is_set():
                exe.spin_once(timeout_sec=0.05)

        spinner = threading.Thread(target=spin, daemon=True)
        spinner.start()
        args = [str(SCRIPT), "--logs", str(tmp_path), "--record", str(tmp_path / "bags"), "--mode", "overlap",
                "--sim-param", "image_size:=64", "--sim-param", "cameras:=[external,left_wrist]",
                "--planner-param", STANDIN, "--executor-param", STANDIN,
                "--executor-param", f"stale_joint_state_s:={STALE_S}"]
        proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        stops: list[tuple[str, float, float]] = []  # (process, stopped at, continued at), wall-clock s
        stopped_pid = None
        try:
            deadline = time.monotonic() + 90
            while not any(p == "moving" for _, p, _ in states) and time.monotonic() < deadline:
                assert proc.poll() is None, proc.stdout.read()
                time.sleep(0.2)
            assert any(p == "moving" for _, p, _ in states), "the stack never moved"
            print(f"moving {time.monotonic() - deadline + 90:.1f} s after the start")
            pids = _pids(proc.pid)
            assert set(pids) == {*TARGETS, "executor"}, pids
            t_start = time.time()
            for i in range(STOPS * len(TARGETS)):
                target, d = TARGETS[i % len(TARGETS)], DURATIONS[(i // len(TARGETS)) % len(DURATIONS)]
                until = time.monotonic() + 3.0  # stop while the arms move (after a sim stop they resume first)
                while time.monotonic() < until and (not states or states[-1][1] != "moving"):
                    time.sleep(0.02)
                stopped_pid = pids[target]
                os.kill(stopped_pid, signal.SIGSTOP)
                t0 = time.time()
                time.sleep(d)
                os.kill(stopped_pid, signal.SIGCONT)
                stopped_pid = None
                stops.append((target, t0, time.time()))
                time.sleep(0.15)
            time.sleep(0.5)
            t_end = time.time()
            print(f"{len(stops)} stops in {t_end - t_start:.1f} s")
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=60)
        finally:
            if stopped_pid is not None:
                os.kill(stopped_pid, signal.SIGCONT)
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            done.set()
            spinner.join(timeout=5)
            exe.remove_node(node)
    assert proc.returncode == 0 and "sim_stack: stopped" in out, out
    window = [s for s in states if t_start - 0.5 <= s[0] <= t_end]
    stamps = np.array([s[0] for s in window])
    gaps = np.diff(stamps)

    def near(t: float) -> list[tuple[str, float]]:  # the stops around time t: (process, s from the stop to t)
        return [(name, round(t - a, 2)) for name, a, _ in stops if -1.5 < t - a < 1.5]

    pauses = [(round(float(g), 3), near(float(stamps[i]))) for i, g in enumerate(gaps) if g > MAX_GAP_S]
    print(f"tick gaps: p50 {np.median(gaps) * 1e3:.0f} ms, p99 {np.percentile(gaps, 99) * 1e3:.0f} ms, "
          f"max {gaps.max() * 1e3:.0f} ms; over {MAX_GAP_S * 1e3:.0f} ms (s, stops near): {pauses}")
    cmd = np.array([c for c in commands if t_start - 0.5 <= c <= t_end])
    cgaps = np.diff(cmd)
    cpauses = [(round(float(g), 3), near(float(cmd[i]))) for i, g in enumerate(cgaps) if g > MAX_GAP_S]
    print(f"command gaps over {MAX_GAP_S * 1e3:.0f} ms: {cpauses}")
    # every sim stop: a stale_joint_states hold within the bound, while the sim is still stopped
    late = []
    for name, a, b in stops:
        if name != "sim_bridge":
            continue
        held = [t for t, phase, why in window if a <= t <= b and phase == "holding" and why == "stale_joint_states"]
        if not held or held[0] - a > HOLD_BOUND_S:
            late.append(round(held[0] - a, 3) if held else None)
    # the arms were moving at most of the stops (the stops landed on a running stack, not a held one)
    moving_at = [next((p for t, p, _ in reversed(window) if t <= a), None) for _, a, _ in stops]
    logs = "\n".join(f"{p.name}: {p.read_text(errors='replace')[-1500:]}" for p in sorted(tmp_path.glob("*.log")))
    assert not pauses, f"the executor's ticks paused (s, stops near): {pauses}\n{logs}"
    assert not cpauses and len(cmd) > 0.9 * len(window), f"the command stream paused (s, stops near): {cpauses}"
    assert not late, f"sim stops without a hold within {HOLD_BOUND_S:.3f} s (s to the hold, None = none): {late}"
    assert moving_at.count("moving") >= 0.7 * len(stops), moving_at
