"""The real stack over DDS: sim bridge + planner + executor with a random-init tiny model.

Plans flow on request, commands stream at 30 Hz and move the robot, the phases follow the replanning
protocol of each mode, and no command is ever beyond the limits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from trajectory_msgs.msg import JointTrajectory

from tests.support.fakes import NAMES
from tests.support.ros_helpers import ros_test_node
from tests.support.stack import Recorder, node, stop_all
from wayvla_ros.convert import seconds_from_stamp
from wayvla_ros.qos import RELIABLE

# the cameras the tiny model reads, no more: a third rendered camera is load the 2-core CI machine does not need
SIM = ["image_size:=64", "camera_rate_hz:=10.0", "cameras:=[external,left_wrist]"]
# overlap run: one controller for all 14 arm joints; wait run: one controller per arm ('{arm}' in the topic)
TRAJECTORY = {"overlap": "/position_joint_trajectory_controller/joint_trajectory",
              "wait": "/{arm}/position_joint_trajectory_controller/joint_trajectory"}


def _enough_plans(rec: Recorder, t0: float) -> bool:
    started = {m.request_id for _, m in rec.states if m.phase == "moving"}
    return sum(1 for t, _ in rec.plans if t >= t0) >= 2 and len(started) >= 3 and rec.states[-1][0] - t0 >= 8.0


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["wait", "overlap"])
# wall-clock behaviour of four processes on a shared 2-core machine: a neighbour's burst can starve them for
# a second; one rerun tells that from a broken stack, which fails both
@pytest.mark.flaky(reruns=1)
def test_plans_flow_commands_stream_and_phases_follow_the_protocol(tmp_path: Path, mode: str) -> None:
    with ros_test_node() as (n, env):
        rec = Recorder(n)
        trajectories: dict[str, list[JointTrajectory]] = {}
        for arm in (("left", "right") if "{arm}" in TRAJECTORY[mode] else ("",)):
            box = trajectories.setdefault(arm, [])
            n.create_subscription(JointTrajectory, TRAJECTORY[mode].replace("{arm}", arm), box.append, RELIABLE)
        procs = [node("wayvla_sim_bridge", "sim_bridge", SIM, env, tmp_path / "sim.log"),
                 node("wayvla_planner_node", "planner", ["checkpoint:=random:tiny"], env, tmp_path / "planner.log"),
                 node("wayvla_executor_node", "executor", ["checkpoint:=random:tiny", f"replan_mode:={mode}",
                                                           f"trajectory_topic:={TRAJECTORY[mode]}",
                                                           "denoise_steps:=4"], env,
                      tmp_path / "executor.log")]
        try:
            logs = lambda: "\n".join(p.output()[-3000:] for p in procs)  # noqa: E731
            assert rec.wait_for(lambda: "moving" in rec.phases(), timeout=90), logs()
            assert not (silent := rec.wait_heard_all(timeout=30)), (silent, logs())
            t0 = rec.states[-1][0]
            rec.spin(8.0)
            # a loaded 2-core machine can stall the planner for seconds: the window grows (up to 30 s more) until
            # it holds what the protocol checks below need (two answered plans, three plans started), no longer
            rec.wait_for(lambda: _enough_plans(rec, t0), timeout=30.0)
        finally:
            stop_all(procs)
    assert not rec.violations, rec.violations[:3]
    assert "denoise_steps=4" in (tmp_path / "executor.log").read_text(errors="replace")  # the expert's Euler steps
    window = [(t, m) for t, m in rec.states if t >= t0]
    # 30 Hz: the executor's ticks (its own stamps) are one period apart. Intervals over 1.5 periods are a state
    # this subscriber lost or a tick the 2-core CI machine starved (four ROS processes share it; rcl timers skip a
    # missed tick rather than drift): they stay out of the median, and the executor's own counter must still show
    # over half the rate (the real-time figures, jitter and missed ticks, are bench/control_loop.py's)
    stamps = np.array([seconds_from_stamp(m.header.stamp) for _, m in window])
    gaps = np.diff(stamps)
    period = np.median(gaps[gaps < 1.5 / 30])
    sent = [m.commands_sent for _, m in window]
    rate = (sent[-1] - sent[0]) / (stamps[-1] - stamps[0])
    why = f"period {period:.4f} s, rate {rate:.1f} Hz, gap percentiles {np.percentile(gaps, [5, 50, 95]).round(4)}"
    assert abs(period - 1 / 30) < 0.002 and rate > 0.5 * 30, why
    n_cmds = sum(1 for t, _ in rec.commands if t >= t0)
    assert abs(n_cmds - len(window)) <= 0.05 * len(window) + 2, (n_cmds, len(window))
    # plans answer requests: every plan carries an id that was requested, decoded by block_ar in <= 8 passes,
    # and every request of the window older than 3 s was answered (by its plan or a newer one). How many plans
    # fit in the window depends on the random model's waypoint durations (a request per plan, sent when its
    # first segment ends, the switch at the next boundary: 32-tick waypoints make a cycle over 2 s), not a rate.
    asked = {m.request_id for _, m in rec.requests}
    answered = [m for t, m in rec.plans if t >= t0]
    assert len(answered) >= 2 and all(m.request_id in asked for m in answered), (len(answered), asked)
    t_end = rec.states[-1][0]
    newest_answer = max(m.request_id for _, m in rec.plans)
    due = [m.request_id for t, m in rec.requests if t0 <= t <= t_end - 3.0]
    assert due and max(due) <= newest_answer, (due, sorted(m.request_id for _, m in rec.plans))
    assert all(m.decoder == "block_ar" and 1 <= m.backbone_passes <= 8 for m in answered)
    # the robot moves
    js = np.array([q for t, q in rec.joint_states if t >= t0])
    assert np.ptp(js[:, :14], axis=0).max() > 0.05
    # protocol, from ExecutorState: a plan's first segment is waypoint 0; a new request follows it
    moving = [(m.request_id, m.waypoint_index) for _, m in window if m.phase == "moving"]
    first_seen: dict[int, int] = {}  # over every state: the plan running at t0 started before the window
    for _, m in rec.states:
        if m.phase == "moving":
            first_seen.setdefault(m.request_id, m.waypoint_index)
    # the plan moving in the first state we heard may have started before discovery matched our subscription
    first_seen.pop(next(m.request_id for _, m in rec.states if m.phase == "moving"))
    assert len(first_seen) >= 2 and all(wi == 0 for wi in first_seen.values()), first_seen
    phases = [m.phase for _, m in window]
    assert set(phases) <= {"moving", "waiting_plan", "waiting_expert", "holding"}
    if mode == "wait":
        # only the first segment of each plan runs, and between two plans the executor waits for the plan
        assert {wi for _, wi in moving} == {0}
        switches = [i for i in range(1, len(window)) if window[i][1].phase == "moving"
                    and window[i - 1][1].phase == "moving" and window[i][1].request_id != window[i - 1][1].request_id]
        assert not switches, "wait mode went from one plan to the next without waiting"
        assert "waiting_plan" in phases
    else:
        # later segments of a plan run while the planner works on the next one
        assert any(wi > 0 for _, wi in moving)
    duty = phases.count("moving") / len(phases)
    assert duty > 0.2, duty
    # the same stream as JointTrajectory for ros2_control controllers: one point per tick, the arm joints
    for arm, trajs in trajectories.items():
        names = [j for j in NAMES if j.startswith(arm)]
        assert len(trajs) > 0.9 * len(rec.commands)
        assert all(list(t.joint_names) == names and len(t.points) == 1 for t in trajs)
        last = trajs[-1].points[0]
        assert len(last.positions) == len(names) and abs(last.time_from_start.nanosec * 1e-9 - 1 / 30) < 1e-3
        idx = [NAMES.index(j) for j in names]
        assert np.allclose(last.positions, rec.commands[-1][1][idx], atol=0.2)
