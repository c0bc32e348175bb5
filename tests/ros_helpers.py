"""Helpers for rclpy integration tests. The process and graph helpers live in `wayvla_ros.testing` (the benches
use them too); this module keeps the import path the tests use."""

from __future__ import annotations

from pathlib import Path

from wayvla_ros.testing import ROS2_RUN, NodeProcess, node_names, ros_test_node, spin_until, topic_names

ROOT = Path(__file__).resolve().parents[1]

__all__ = ["ROOT", "ROS2_RUN", "NodeProcess", "node_names", "ros_test_node", "spin_until", "topic_names"]
