"""Dependencies point down only: the ROS-free layers (core, sim, eval) import no ROS, and no node package imports
another node package (docs/architecture.md, "Layers")."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ROS_FREE = ("wayvla_core", "wayvla_sim", "wayvla_eval")
NODES = ("wayvla_planner_node", "wayvla_executor_node", "wayvla_sim_bridge", "wayvla_telemetry")
ROS_IMPORT = re.compile(r"^\s*(from|import)\s+(rclpy|rosgraph_msgs|sensor_msgs|std_msgs|builtin_interfaces|wayvla_msgs|"
                        r"wayvla_ros|wayvla_planner_node|wayvla_executor_node|wayvla_sim_bridge|wayvla_telemetry|"
                        r"wayvla_bringup)\b", re.M)


def sources(package: str) -> list[Path]:
    files = sorted((ROOT / package / package).rglob("*.py"))
    assert files, f"no sources found for {package}"
    return files


@pytest.mark.parametrize("package", ROS_FREE)
def test_the_ros_free_packages_import_no_ros(package: str) -> None:
    bad = [f"{f.relative_to(ROOT)}: {m.group(0).strip()}" for f in sources(package)
           for m in ROS_IMPORT.finditer(f.read_text())]
    assert not bad, "ROS imported by a ROS-free package:\n" + "\n".join(bad)


@pytest.mark.parametrize("package", NODES)
def test_no_node_package_imports_another(package: str) -> None:
    others = "|".join(n for n in NODES if n != package)
    pat = re.compile(rf"^\s*(from|import)\s+({others})\b", re.M)
    bad = [f"{f.relative_to(ROOT)}: {m.group(0).strip()}" for f in sources(package)
           for m in pat.finditer(f.read_text())]
    assert not bad, "a node package imports another:\n" + "\n".join(bad)


def test_evaluation_and_sim_load_without_rclpy() -> None:
    """Importing every ROS-free module leaves rclpy unloaded (imports inside functions included where they run)."""
    mods = [f"{p}." + ".".join(f.relative_to(ROOT / p).with_suffix("").parts[1:])
            for p in ROS_FREE for f in sources(p) if f.name != "__init__.py"]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n    importlib.import_module(m)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'wayvla_ros', 'wayvla_msgs'))\n"
            "print(bad)\nsys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
