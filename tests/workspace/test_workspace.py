"""The colcon workspace installs every node executable where `ros2 run` finds it."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

ROOT = Path(__file__).resolve().parents[2]
EXECUTABLES = [
    ("wayvla_planner_node", "planner"),
    ("wayvla_executor_node", "executor"),
    ("wayvla_sim_bridge", "sim_bridge"),
    ("wayvla_telemetry", "recorder"),
    ("wayvla_telemetry", "player"),
]


@pytest.mark.parametrize(("package", "executable"), EXECUTABLES)
def test_executable_resolves_through_ament_index(package: str, executable: str) -> None:
    prefix = Path(get_package_prefix(package))
    assert prefix == ROOT / "install" / package
    exe = prefix / "lib" / package / executable
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert (Path(get_package_share_directory(package)) / "package.xml").is_file()


def test_ros2_run_reports_unknown_package_and_executable() -> None:
    script = ROOT / "bringup_scripts" / "ros2_run.sh"
    out = subprocess.run([str(script), "no_such_pkg", "x"], capture_output=True, text=True)
    assert out.returncode != 0 and "no_such_pkg" in out.stderr
    out = subprocess.run([str(script), "wayvla_planner_node", "no_such_exe"], capture_output=True, text=True)
    assert out.returncode != 0 and "no_such_exe" in out.stderr


def test_wayvla_core_imports_no_ros() -> None:
    code = ("import sys, wayvla_core, wayvla_core.types; "
            "bad = [m for m in sys.modules if m.startswith(('rclpy', 'rosidl', 'wayvla_msgs'))]; "
            "assert not bad, bad")
    subprocess.run([os.sys.executable, "-c", code], check=True)
