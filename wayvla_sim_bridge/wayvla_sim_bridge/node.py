"""Sim bridge node: plays the dual-arm robot in MuJoCo (skeleton stage: topics and services only)."""

from __future__ import annotations

from rclpy.node import Node
from sensor_msgs.msg import Image, JointState

from wayvla_msgs.srv import ResetTask, TaskStatus
from wayvla_ros.params import Param, declare_params
from wayvla_ros.qos import RELIABLE, SENSOR
from wayvla_ros.run import main_for

PARAMS = [
    Param("task", "pepper_banana", "task loaded at start", choices=("pepper_banana", "pepper_swap", "shelf_placement")),
    Param("seed", 0, "initial-state seed", min=0),
    Param("real_time_factor", 1.0, "simulated seconds per wall-clock second", min=0.01, max=100.0),
    Param("joint_state_rate_hz", 100.0, "/joint_states publish rate", min=1.0, max=1000.0),
    Param("camera_rate_hz", 10.0, "image publish rate per camera", min=0.1, max=60.0),
    Param("image_size", 224, "rendered image width and height, pixels", min=16, max=1024),
]


class SimBridgeNode(Node):
    def __init__(self) -> None:
        super().__init__("sim_bridge")
        self.params = declare_params(self, PARAMS)
        self.commands_received = 0
        self.joint_state_pub = self.create_publisher(JointState, "/joint_states", SENSOR)
        self.image_pubs = {cam: self.create_publisher(Image, f"/camera/{cam}/image_raw", SENSOR)
                           for cam in ("external", "left_wrist", "right_wrist")}
        self.create_subscription(JointState, "/wayvla/joint_command", self._on_command, RELIABLE)
        self.create_service(ResetTask, "/sim/reset", self._on_reset)
        self.create_service(TaskStatus, "/sim/task_status", self._on_status)
        self.get_logger().info(f"sim bridge serving /joint_states and cameras (task={self.params['task']}); "
                               "physics is not wired in yet")

    def _on_command(self, msg: JointState) -> None:
        self.commands_received += 1
        self.get_logger().info(f"joint command received (#{self.commands_received})")

    def _on_reset(self, request: ResetTask.Request, response: ResetTask.Response) -> ResetTask.Response:
        response.success = False
        response.message = "no simulator is loaded yet"
        return response

    def _on_status(self, request: TaskStatus.Request, response: TaskStatus.Response) -> TaskStatus.Response:
        response.task = self.params["task"]
        response.message = "no simulator is loaded yet"
        return response


def main() -> None:
    main_for(SimBridgeNode)
