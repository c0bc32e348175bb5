"""wayvla_msgs import and survive a CDR round trip through rclpy.serialization."""

from __future__ import annotations

from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message

from wayvla_msgs.msg import ExecutorState, PlanRejection, PlanRequest, Waypoint, WaypointPlan
from wayvla_msgs.srv import ResetTask, TaskStatus


def test_waypoint_plan_round_trip() -> None:
    plan = WaypointPlan(request_id=7, joint_names=[f"left_joint_{i}" for i in range(1, 8)],
                        gripper_names=["left_gripper", "right_gripper"], ends_plan=True, decoder="block_ar",
                        backbone_passes=8, decode_start=Time(sec=1, nanosec=5), decode_end=Time(sec=1, nanosec=9),
                        injected_delay_ms=125.0)
    plan.header.frame_id = "obs"
    plan.waypoints = [Waypoint(q=[0.1 * i] * 7, gripper_closed=[True, False], duration=i + 1) for i in range(7)]
    back = deserialize_message(serialize_message(plan), WaypointPlan)
    assert back == plan
    assert list(back.waypoints[3].q) == [0.30000000000000004] * 7
    assert back.waypoints[6].duration == 7


def test_other_messages_round_trip() -> None:
    for msg in (PlanRequest(request_id=3, instruction="put the pepper in the box"),
                ExecutorState(phase=ExecutorState.PHASE_MOVING, request_id=3, waypoint_index=2,
                              expert_latency_ms=21.5, plans_rejected=1),
                PlanRejection(request_id=4, reason="joint 'left_joint_1' out of limits")):
        assert deserialize_message(serialize_message(msg), type(msg)) == msg


def test_phase_constants_and_service_types() -> None:
    assert {ExecutorState.PHASE_MOVING, ExecutorState.PHASE_WAITING_PLAN, ExecutorState.PHASE_WAITING_EXPERT,
            ExecutorState.PHASE_HOLDING, ExecutorState.PHASE_IDLE} == {
        "moving", "waiting_plan", "waiting_expert", "holding", "idle"}
    req = ResetTask.Request(task="pepper_swap", seed=12)
    assert deserialize_message(serialize_message(req), ResetTask.Request) == req
    assert TaskStatus.Response(success=True, steps=10).steps == 10

