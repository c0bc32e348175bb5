"""Executor node: the 30 Hz control loop that turns waypoint plans into joint commands.

Skeleton stage: parameters, topics and the 30 Hz state publisher are real; plans are
counted but not executed until the executor issue wires in the expert.
"""

from __future__ import annotations

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import JointState

from wayvla_msgs.msg import ExecutorState, PlanRequest, WaypointPlan
from wayvla_ros.params import Param, declare_params
from wayvla_ros.qos import RELIABLE, SENSOR
from wayvla_ros.run import main_for

PARAMS = [
    Param("checkpoint", "", "checkpoint directory (safetensors + config); empty = the bundled default"),
    Param("control_rate_hz", 30.0, "control loop rate", min=1.0, max=1000.0),
    Param("replan_mode", "wait", "receding-horizon replanning mode", choices=("wait", "overlap")),
    Param("stale_joint_state_s", 0.1, "joint states older than this make the executor hold", min=0.001, max=10.0),
    Param("planner_timeout_s", 5.0, "no plan this long after a request makes the executor hold",
          min=0.01, max=600.0),
]


class ExecutorNode(Node):
    def __init__(self) -> None:
        super().__init__("executor")
        self.params = declare_params(self, PARAMS)
        self.plans_received = 0
        self.latest_joint_state: JointState | None = None
        self.create_subscription(JointState, "/joint_states", self._on_joint_state, SENSOR)
        self.create_subscription(WaypointPlan, "/wayvla/plan", self._on_plan, RELIABLE)
        self.command_pub = self.create_publisher(JointState, "/wayvla/joint_command", RELIABLE)
        self.request_pub = self.create_publisher(PlanRequest, "/wayvla/plan_request", RELIABLE)
        self.state_pub = self.create_publisher(ExecutorState, "/wayvla/executor_state", RELIABLE)
        self.timer = self.create_timer(1.0 / self.params["control_rate_hz"], self._tick,
                                       callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(f"executor serving /wayvla/plan -> /wayvla/joint_command at "
                               f"{self.params['control_rate_hz']:.0f} Hz (replan_mode={self.params['replan_mode']})")

    def _on_joint_state(self, msg: JointState) -> None:
        self.latest_joint_state = msg

    def _on_plan(self, msg: WaypointPlan) -> None:
        self.plans_received += 1
        self.get_logger().info(f"plan {msg.request_id} received (#{self.plans_received}) with "
                               f"{len(msg.waypoints)} waypoints; no expert is wired in yet")

    def _tick(self) -> None:
        state = ExecutorState(phase=ExecutorState.PHASE_IDLE)
        state.header.stamp = self.get_clock().now().to_msg()
        self.state_pub.publish(state)


def main() -> None:
    main_for(ExecutorNode)
