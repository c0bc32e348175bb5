"""Planner node: keeps the latest observation and answers PlanRequests with WaypointPlans.

Skeleton stage: subscriptions, publisher and parameters are real; decoding is filled
in by the planner issue, so until then a request is logged and counted, not answered.
"""

from __future__ import annotations

from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String

from wayvla_msgs.msg import PlanRequest, WaypointPlan
from wayvla_ros.params import Param, declare_params
from wayvla_ros.qos import LATCHED, RELIABLE, SENSOR
from wayvla_ros.run import main_for

PARAMS = [
    Param("checkpoint", "", "checkpoint directory (safetensors + config); empty = the bundled default"),
    Param("decoder", "block_ar", "plan decoder", choices=("block_ar", "token_ar")),
    Param("cameras", ["external", "left_wrist"], "camera names fed to the model, in order"),
    Param("temperature", 0.0, "sampling temperature; 0 = greedy", min=0.0, max=10.0),
    Param("injected_delay_ms", 0.0, "fixed latency added to every plan (latency studies)", min=0.0, max=60000.0),
]


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("planner")
        self.params = declare_params(self, PARAMS)
        self.requests_received = 0
        self.latest_images: dict[str, Image] = {}
        self.latest_joint_state: JointState | None = None
        self.instruction = ""
        for cam in ("external", "left_wrist", "right_wrist"):
            self.create_subscription(Image, f"/camera/{cam}/image_raw",
                                     lambda msg, cam=cam: self.latest_images.__setitem__(cam, msg), SENSOR)
        self.create_subscription(JointState, "/joint_states", self._on_joint_state, SENSOR)
        self.create_subscription(String, "/wayvla/instruction", self._on_instruction, LATCHED)
        self.create_subscription(PlanRequest, "/wayvla/plan_request", self._on_request, RELIABLE)
        self.plan_pub = self.create_publisher(WaypointPlan, "/wayvla/plan", RELIABLE)
        self.get_logger().info(f"planner serving /wayvla/plan_request -> /wayvla/plan "
                               f"(decoder={self.params['decoder']}, cameras={self.params['cameras']})")

    def _on_joint_state(self, msg: JointState) -> None:
        self.latest_joint_state = msg

    def _on_instruction(self, msg: String) -> None:
        self.instruction = msg.data
        self.get_logger().info(f"instruction: {msg.data!r}")

    def _on_request(self, msg: PlanRequest) -> None:
        self.requests_received += 1
        self.get_logger().info(f"plan request {msg.request_id} received (#{self.requests_received}); "
                               "no decoder is wired in yet")


def main() -> None:
    main_for(PlannerNode)
