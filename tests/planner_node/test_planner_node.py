"""The planner node over DDS: requests arriving during a decode are coalesced to the newest; timings and
injected latency are carried on the plan; and the plain pieces (latency injection, Plan <-> msg)."""

from __future__ import annotations

import itertools
import re
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.ros_helpers import ros_test_node
from tests.support.stack import STANDIN, Recorder, fake_sim, node, stop_all
from wayvla_core.types import Plan, Waypoint
from wayvla_msgs.msg import PlanRequest
from wayvla_ros.convert import seconds_from_stamp
from wayvla_ros.latency import LatencyInjection
from wayvla_ros.plan_msgs import msg_to_plan, plan_to_msg
from wayvla_ros.policy_factory import PolicyLoadError, make_policies
from wayvla_ros.qos import RELIABLE


@pytest.mark.integration
def test_requests_during_a_decode_are_coalesced_to_the_newest_and_timings_are_reported(tmp_path: Path) -> None:
    with ros_test_node() as (n, env):
        rec = Recorder(n)
        pub = n.create_publisher(PlanRequest, "/wayvla/plan_request", RELIABLE)
        procs = [fake_sim(env, tmp_path / "sim.log", static=True),
                 node("wayvla_planner_node", "planner", [STANDIN, "injected_delay_ms:=2000.0", "decoder:=token_ar"],
                      env, tmp_path / "planner.log")]
        try:
            for warm in range(1, 30):  # wait until the planner answers our newest request: nothing is queued then
                pub.publish(PlanRequest(request_id=warm))
                if rec.wait_for(lambda warm=warm: any(m.request_id == warm for _, m in rec.plans), timeout=3.0):
                    break
            rec.plans.clear()
            t_sent = time.time()
            # the first starts decoding; the other three arrive while it runs (2 s: ample on a loaded 2-core CI)
            first_id = warm + 10
            for rid in range(first_id, first_id + 4):
                pub.publish(PlanRequest(request_id=rid))
                # the first alone long enough that the worker has taken it before the rest arrive (at 50 ms a
                # loaded machine's DDS once delivered it with the next, and the newest was taken instead)
                rec.spin(0.5 if rid == first_id else 0.05)
            assert rec.wait_for(lambda: len(rec.plans) >= 2, timeout=15), procs[1].output()
            rec.spin(3.0)  # a third plan (an uncoalesced request) would arrive within this
        finally:
            stop_all(procs)
    ids = [m.request_id for _, m in rec.plans]
    # the first and the newest are answered, at least one in between is dropped (a FIFO would answer all four)
    assert ids[0] == first_id and ids[-1] == first_id + 3 and ids == sorted(ids) and len(ids) < 4, ids
    got = seconds_from_stamp
    plans = [m for _, m in rec.plans]
    for a, b in itertools.pairwise(plans):
        assert got(b.decode_start) >= got(a.decode_end)  # one decode at a time
    # a request is decoded only if it was the newest when the worker took it (DDS may deliver one of the
    # three late on a loaded machine: it is then answered on its own, and the rest still coalesce)
    for a, b in itertools.pairwise(plans[1:]):
        assert got(b.request_received) >= got(a.decode_start) - 0.05, (ids, a, b)
    first = plans[0]
    assert t_sent - 0.5 < got(first.request_received) <= got(first.decode_start) <= got(first.decode_end)
    assert first.injected_delay_ms == pytest.approx(2000.0, abs=1.0)
    assert first.decoder == "token_ar" and first.backbone_passes == 1 + 3 * 17
    assert rec.plans[1][0] - rec.plans[0][0] >= 1.9  # the second decode also waited its injected 2 s
    assert first.header.stamp.sec > 0  # stamped with the observation (joint state) time


def test_latency_injection_adds_or_pads_fixed_or_sampled_delays() -> None:
    t0 = time.perf_counter()
    assert LatencyInjection(50.0, mode="add").sleep_after(0.01) == pytest.approx(50.0)
    assert time.perf_counter() - t0 >= 0.05
    assert LatencyInjection(50.0, mode="pad").sleep_after(0.03) == pytest.approx(20.0)
    assert LatencyInjection(50.0, mode="pad").sleep_after(0.08) == 0.0
    inj = LatencyInjection(100.0, 20.0, seed=1)
    draws = np.array([inj.sample_ms() for _ in range(2000)])
    assert abs(draws.mean() - 100.0) < 2.0 and abs(draws.std() - 20.0) < 2.0 and draws.min() >= 0.0
    assert draws[0] == LatencyInjection(100.0, 20.0, seed=1).sample_ms()  # seeded
    with pytest.raises(ValueError, match="mode"):
        LatencyInjection(1.0, mode="sometimes")


def test_plan_message_round_trip() -> None:
    plan = Plan([Waypoint(np.linspace(-1, 1, 14), np.array([True, False]), 12),
                 Waypoint(np.zeros(14), np.array([False, False]), 32)], ends=True, decoder="block_ar",
                backbone_passes=4)
    msg = plan_to_msg(plan, 7, [f"j{i}" for i in range(14)], ["l", "r"], stamp_s=12.5, request_received_s=12.6,
                      decode_start_s=12.7, decode_end_s=12.9, injected_delay_ms=3.0)
    back = msg_to_plan(msg)
    assert msg.request_id == 7 and msg.ends_plan and msg.backbone_passes == 4
    assert seconds_from_stamp(msg.header.stamp) == pytest.approx(12.5)
    assert [w.duration for w in back.waypoints] == [12, 32] and back.ends and back.decoder == "block_ar"
    assert np.allclose(back.waypoints[0].q, plan.waypoints[0].q)
    assert back.waypoints[0].gripper_closed.tolist() == [True, False]


def test_policy_factory_names_what_is_wrong_with_a_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(PolicyLoadError, match="is not a checkpoint directory"):
        make_policies(str(tmp_path / "missing"), ("planner",))
    with pytest.raises(PolicyLoadError, match="write 'random:tiny'"):
        make_policies("tiny", ("planner",))  # the old spelling names the new one
    with pytest.raises(PolicyLoadError, match="python:MODULE:FUNCTION"):
        make_policies("python:no_such_module:make", ("executor",))
    with pytest.raises(PolicyLoadError, match="subset"):
        make_policies("random:tiny", ("critic",))
    made = make_policies("python:wayvla_ros.standin_policy:make", ("planner", "executor"))
    assert set(made) == {"planner", "executor"}


def test_nodes_feed_the_checkpoints_own_cameras_unless_told_and_refuse_a_mismatch() -> None:
    from wayvla_core.models.configs import with_cameras
    from wayvla_ros.params import ParameterError
    from wayvla_ros.policy_factory import resolve_cameras

    three = make_policies("random:tiny", ("planner",))["planner"]
    three.model.cfg = with_cameras(three.model.cfg, ("external", "left_wrist", "right_wrist"))
    assert resolve_cameras(three, []) == ["external", "left_wrist", "right_wrist"]  # the default: the model's
    assert resolve_cameras(three, ["external", "left_wrist", "right_wrist"]) == list(three.model.cfg.cameras)
    with pytest.raises(ParameterError, match=r"reads \["):  # a camera short: said, with the value to set
        resolve_cameras(three, ["external", "left_wrist"])
    standin = make_policies("python:wayvla_ros.standin_policy:make", ("planner",))["planner"]
    assert resolve_cameras(standin, []) == ["external", "left_wrist"]  # no model: it says so itself

    class Unsaid:  # a policy that does not say which cameras it reads is told
        pass

    with pytest.raises(ParameterError, match="set cameras"):
        resolve_cameras(Unsaid(), [])
    assert resolve_cameras(Unsaid(), ["external"]) == ["external"]


@pytest.mark.integration
def test_a_planner_asked_for_onnx_passes_exports_them_at_start_and_plans(tmp_path: Path) -> None:
    with ros_test_node() as (n, env):
        rec = Recorder(n)
        pub = n.create_publisher(PlanRequest, "/wayvla/plan_request", RELIABLE)
        procs = [fake_sim(env, tmp_path / "sim.log", static=True),
                 node("wayvla_planner_node", "planner", ["checkpoint:=random:tiny", "planner_compile:=onnx"], env,
                      tmp_path / "planner.log")]
        decoded = lambda: [m for _, m in rec.plans if m.backbone_passes]  # noqa: E731
        try:
            # the start exports first: requests go unanswered until it is done; one that comes before the planner
            # has the sim's first frames gets an empty plan (a start that reads its export from the cache is quick)
            for rid in range(1, 60):
                pub.publish(PlanRequest(request_id=rid))
                if rec.wait_for(lambda: bool(decoded()), timeout=3.0):
                    break
            assert decoded(), procs[1].output()
        finally:
            stop_all(procs)
        assert all(not m.waypoints for _, m in rec.plans if not m.backbone_passes)
    log = procs[1].output()
    # exported by the warm-up plan, before the first request: Block-AR's one pass length
    made = "(exported|read from the cache) in"  # an earlier test's export of these weights may be on disk
    assert re.search(f"planner passes: ONNX Runtime for the prefill, {made} .*; ONNX Runtime for 19-token passes, "
                     f"{made}", log), log
    assert log.index("planner passes:") < log.index("planner serving"), log
    assert decoded()[0].decoder == "block_ar" and decoded()[0].backbone_passes >= 2
