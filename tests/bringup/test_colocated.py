"""Co-located mode (planner + executor nodes in one process, one model) gives the same plans as the
separate planner process for the same observation, and reuses the planner's prefix for first segments."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.ros_helpers import NodeProcess, node_names, ros_test_node
from tests.support.stack import Recorder, call_set_bool, fake_sim, node, stop_all
from wayvla_msgs.msg import PlanRequest, WaypointPlan
from wayvla_ros.qos import RELIABLE


def _ask(rec: Recorder, pub, rid: int, proc: NodeProcess, timeout: float = 60.0) -> WaypointPlan:
    """The first non-empty plan: the node may still be loading its model, and a planner without an
    observation yet answers at once with an empty plan, so empty answers are retried for ``timeout`` s (not a
    number of times: 30 tries took 0.13 s in CI, before the node's first joint state). If none comes, the
    message holds the node's account of the requests and its thread stacks."""
    end, request_id = time.monotonic() + timeout, rid
    while time.monotonic() < end:
        pub.publish(PlanRequest(request_id=request_id))
        if rec.wait_for(lambda r=request_id: any(m.request_id == r for _, m in rec.plans), timeout=2.0):
            plan = next(m for _, m in rec.plans if m.request_id == request_id)
            if plan.waypoints:
                return plan
            rec.spin(0.2)  # an empty plan: the node has no observation yet
        request_id += 1
    asked = range(rid, request_id)
    answered = sorted({m.request_id for _, m in rec.plans if m.request_id in asked})
    looped = sorted({m.request_id for _, m in rec.requests if m.request_id in asked})
    # the node's own account (its planner logs at debug here): which requests it took, which it answered
    taken = [ln for ln in proc.output().splitlines() if re.search(r"plan (request )?\d+[: ]", ln)][-12:]
    raise AssertionError(f"no non-empty plan in {timeout:.0f} s for requests {rid}..{request_id - 1} (answered: "
                         f"{answered}; our requests seen by our own subscription: {looped}); joint states seen "
                         f"here: {len(rec.joint_states)}; subscriptions matched to our request publisher: "
                         f"{pub.get_subscription_count()}, publishers of /wayvla/plan in the graph: "
                         f"{rec.node.count_publishers('/wayvla/plan')}; the node's log of requests:\n"
                         + "\n".join(taken) + f"\nits threads:\n{proc.dump_stacks()[-6000:]}")


@pytest.mark.integration
def test_colocated_plans_equal_separate_process_plans(tmp_path: Path) -> None:
    # The planner's observation includes the commanded gripper state (from the executor's commands). Here the
    # two planners must see the same observation, but only the co-located one has an executor that commands
    # (it may close a gripper before it is disabled): both planners read a command topic nobody publishes on,
    # so the measured widths decide for both.
    params = ["checkpoint:=random:tiny", "seed:=0", "planner:command_topic:=/test/no_commands"]
    with ros_test_node() as (n, env):
        rec = Recorder(n)
        pub = n.create_publisher(PlanRequest, "/wayvla/plan_request", RELIABLE)
        sim = fake_sim(env, tmp_path / "sim.log", static=True)  # the observation stays the same
        procs = [sim]
        try:
            planner = node("wayvla_planner_node", "planner", params, env, tmp_path / "planner.log")
            procs.append(planner)
            assert rec.wait_for(lambda: len(rec.joint_states) > 10, timeout=30)
            rec.spin(0.5)  # the planner has images and joint states
            separate = _ask(rec, pub, 1000, planner)
            planner.stop()
            colo = node("wayvla_bringup", "colocated", params, env, tmp_path / "colocated.log",
                        debug_loggers=("planner",))  # its log says which requests it took and answered
            procs.append(colo)
            assert rec.wait_for(lambda: {"planner", "executor"} <= node_names(n), timeout=60), colo.output()
            call_set_bool(rec, "/executor/enable", False)  # no requests of its own while we compare
            rec.spin(0.5)
            together = _ask(rec, pub, 2000, colo)
            # the co-located executor runs plans too, reusing the planner's prefix for their first segment
            call_set_bool(rec, "/executor/enable", True)
            t_on = rec.states[-1][0] if rec.states else 0.0
            assert rec.wait_for(lambda: rec.phases(t_on).count("moving") > 20, timeout=60), colo.output()[-2000:]
        finally:
            stop_all(procs)
    assert len(separate.waypoints) == len(together.waypoints) > 0
    assert separate.ends_plan == together.ends_plan and separate.backbone_passes == together.backbone_passes
    for a, b in zip(separate.waypoints, together.waypoints, strict=True):
        assert np.allclose(a.q, b.q, atol=1e-6) and list(a.gripper_closed) == list(b.gripper_closed)
        assert a.duration == b.duration
    log = colo.log_path.read_text(errors="replace")
    m = re.search(r"prefix K/V reused for (\d+) first segments, recomputed for (\d+)", log)
    assert m and int(m.group(1)) > 0, log[-2000:]
    assert not rec.violations, rec.violations[:3]
