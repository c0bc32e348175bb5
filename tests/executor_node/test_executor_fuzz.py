"""1,000 malformed plans answering the executor's own request: it survives, executes none, counts them all."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.fakes import GRIPPERS, NAMES
from tests.support.ros_helpers import ros_test_node
from tests.support.stack import DEEP, STANDIN, Recorder, fake_sim, node, stop_all
from wayvla_msgs.msg import Waypoint, WaypointPlan

N = 1000


def _plan(rid: int, qs: list[list[float]], ds: list[int], names=None, grippers=None, flags=None) -> WaypointPlan:
    msg = WaypointPlan(request_id=rid, joint_names=list(NAMES if names is None else names),
                       gripper_names=list(GRIPPERS if grippers is None else grippers), decoder="block_ar")
    for q, d in zip(qs, ds, strict=True):
        msg.waypoints.append(Waypoint(q=[float(v) for v in q], gripper_closed=flags or [False, False], duration=d))
    return msg


def malformed(rid: int, i: int, rng: np.random.Generator) -> WaypointPlan:
    q = list(rng.uniform(-0.3, 0.3, 14))
    k = int(rng.integers(1, 4))
    kind = i % 11
    if kind == 0:
        names = list(NAMES)
        names[int(rng.integers(14))] = "elbow_joint"
        return _plan(rid, [q] * k, [8] * k, names=names)
    if kind == 1:
        return _plan(rid, [q[:13]] * k, [8] * k, names=NAMES[:13])
    if kind == 2:
        return _plan(rid, [q + [0.1]] * k, [8] * k)  # 15 values for 14 names
    if kind == 3:
        bad = list(q)
        bad[int(rng.integers(14))] = float(rng.choice([np.nan, np.inf, -np.inf]))
        return _plan(rid, [q] * (k - 1) + [bad], [8] * k)
    if kind == 4:
        bad = list(q)
        bad[int(rng.integers(14))] = float(rng.choice([-1, 1]) * rng.uniform(3.2, 50.0))
        return _plan(rid, [bad] * k, [8] * k)
    if kind == 5:
        return _plan(rid, [q] * k, [8] * (k - 1) + [0])
    if kind == 6:
        return _plan(rid, [q] * k, [int(rng.integers(33, 256))] * k)
    if kind == 7:
        n = int(rng.integers(8, 13))
        return _plan(rid, [q] * n, [8] * n)
    if kind == 8:
        return WaypointPlan(request_id=rid)  # empty: no names, nothing
    if kind == 9:
        return _plan(rid, [q] * k, [8] * k, grippers=["left_gripper"])
    return _plan(rid, [q] * k, [8] * k, flags=[True])


@pytest.mark.integration
def test_malformed_plans_are_rejected_counted_and_never_executed(tmp_path: Path) -> None:
    with ros_test_node() as (n, env):
        rec = Recorder(n)
        procs = [fake_sim(env, tmp_path / "sim.log"),
                 node("wayvla_executor_node", "executor", [STANDIN, "planner_timeout_s:=600.0"], env,
                      tmp_path / "executor.log")]
        # deep history: every malformed plan must reach the executor even when it falls behind under load
        pub = n.create_publisher(WaypointPlan, "/wayvla/plan", DEEP)
        try:
            assert rec.wait_for(lambda: rec.requests and pub.get_subscription_count() > 0, timeout=60), \
                procs[1].output()
            rid = rec.requests[-1][1].request_id
            rng = np.random.default_rng(0)
            t0 = time.monotonic()
            for i in range(N):
                pub.publish(malformed(rid, i, rng))
                if i % 25 == 24:
                    # flow control: at most ~75 plans in flight, inside the executor's plan queue (depth 100),
                    # so a loaded machine cannot make DDS drop any of them before the executor sees it
                    rec.wait_for(lambda n_sent=i + 1: len(rec.rejections) >= n_sent - 50, timeout=20)
            assert rec.wait_for(lambda: rec.states and rec.states[-1][1].plans_rejected >= N, timeout=30), (
                rec.states[-1][1].plans_rejected if rec.states else None, len(rec.rejections))
            rec.spin(0.5)
            during = [m for t, m in rec.states if t >= t0]
            cmds = np.array([q for t, q in rec.commands if t >= t0])
            alive = procs[1].proc.poll() is None
            # then a valid plan answering the newest request is executed: the malformed ones would have been
            # (the newest may be a later one: a hold on a late joint state re-asks)
            moved = False
            for _ in range(10):  # answer the newest request (a hold may have re-asked meanwhile)
                pub.publish(_plan(rec.requests[-1][1].request_id, [[0.1] * 14], [10]))
                if rec.wait_for(lambda: rec.states[-1][1].phase == "moving", timeout=1.5):
                    moved = True
                    break
        finally:
            stop_all(procs)
    assert alive
    assert during[-1].plans_rejected == N
    assert len(rec.rejections) == N and all(r.request_id == rid and r.reason for r in rec.rejections)
    assert all(m.phase != "moving" for m in during)
    assert np.ptp(cmds, axis=0).max() < 1e-9  # the arms never moved
    assert moved
    assert not rec.violations, rec.violations[:3]
