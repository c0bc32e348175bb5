"""Helpers for rclpy integration tests. The process and graph helpers live in `wayvla_ros.testing` (the benches
use them too); this module keeps the import path the tests use."""

from __future__ import annotations

import subprocess
from pathlib import Path

from wayvla_ros.testing import ROS2_RUN, NodeProcess, node_names, ros_test_node, spin_until, topic_names

ROOT = Path(__file__).resolve().parents[2]

__all__ = ["ROOT", "ROS2_RUN", "NodeProcess", "node_names", "ros_test_node", "spin_until", "topic_names"]


def child_pids(pid: int, recursive: bool = False) -> set[int]:
    """The processes whose parent is `pid` (and theirs, with `recursive`)."""
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    kids = {int(p) for p in out.split()}
    return kids | {g for k in kids for g in child_pids(k, True)} if recursive else kids
