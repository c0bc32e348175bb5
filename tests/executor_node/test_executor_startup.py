"""Start-up order over DDS: an executor that comes up before any planner does not lose its first request."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from tests.support.ros_helpers import ros_test_node, spin_until
from tests.support.stack import STANDIN, fake_sim, node, stop_all
from wayvla_msgs.msg import ExecutorState, PlanRequest
from wayvla_ros.qos import RELIABLE


@pytest.mark.integration
def test_the_first_request_waits_for_a_planner(tmp_path: Path) -> None:
    # The request topic is volatile: a request published before a planner subscribes reaches no one. It used to
    # be lost, and the executor held for planner_timeout_s before asking again (5 s of every `make demo`); now the
    # open request goes out again when a subscriber joins.
    with ros_test_node() as (n, env):
        states: list[ExecutorState] = []
        n.create_subscription(ExecutorState, "/wayvla/executor_state", states.append, RELIABLE)
        procs = [fake_sim(env, tmp_path / "sim.log"),
                 node("wayvla_executor_node", "executor", [STANDIN, "planner_timeout_s:=60.0"], env,
                      tmp_path / "executor.log")]
        try:
            waiting = lambda: any(m.phase == "waiting_plan" for m in states)  # noqa: E731 - asked already
            assert spin_until(n, waiting, timeout=60), procs[1].output()[-2000:]
            spin_until(n, lambda: False, timeout=1.0)  # the request is a second old, and no planner is there
            requests: list[PlanRequest] = []
            n.create_subscription(PlanRequest, "/wayvla/plan_request", requests.append, RELIABLE)  # a planner
            t0 = time.monotonic()
            assert spin_until(n, lambda: bool(requests), timeout=10), procs[1].output()[-2000:]
            waited = time.monotonic() - t0
        finally:
            stop_all(procs)
    # the newest request (a start-up hold may have replaced the first one), long before the 60 s planner timeout
    assert waited < 10 and requests[0].request_id >= 1
