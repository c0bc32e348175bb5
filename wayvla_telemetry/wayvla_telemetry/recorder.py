"""Recorder node (skeleton stage): parameters and graph presence; bag writing comes with the telemetry issue."""

from __future__ import annotations

from rclpy.node import Node

from wayvla_ros.params import Param, declare_params
from wayvla_ros.run import main_for

PARAMS = [
    Param("topics", [""], "topics to record; [''] = every topic discovered, including later ones"),
    Param("output", "", "bag directory to create; empty = bags/<timestamp>"),
    Param("storage", "mcap", "rosbag2 storage plugin", choices=("mcap", "sqlite3")),
]


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        self.params = declare_params(self, PARAMS)
        self.get_logger().info("recorder up; bag writing is not wired in yet")


def main() -> None:
    main_for(RecorderNode)
