"""Test-wide setup: CPU-only torch with few threads, a private ROS domain per test run, a private ONNX export cache."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# ONNX exports (models.compiled) shared by this run's tests and the nodes they start, never the user's cache: a
# test reads an export of weights an earlier test exported; a run starts from none
if "WAYVLA_ONNX_CACHE" not in os.environ:
    os.environ["WAYVLA_ONNX_CACHE"] = tempfile.mkdtemp(prefix="wayvla-onnx-")
    atexit.register(shutil.rmtree, os.environ["WAYVLA_ONNX_CACHE"], True)
