"""Test-wide setup: CPU-only torch with few threads, a private ROS domain per test process (each pytest-xdist worker
its own), a private ONNX export cache."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# `make test` runs the suite on pytest-xdist workers: each holds a domain of its own (domain_coordinator reserves it
# by a port, as launch_testing does) so that one worker's nodes never discover another's
if os.environ.get("PYTEST_XDIST_WORKER"):
    import domain_coordinator

    _domain_lease = domain_coordinator.domain_id()
    os.environ["ROS_DOMAIN_ID"] = str(_domain_lease.__enter__())
    atexit.register(_domain_lease.__exit__, None, None, None)

# ONNX exports (models.compiled) shared by this run's tests and the nodes they start, never the user's cache: a
# test reads an export of weights an earlier test exported; a run starts from none
if "WAYVLA_ONNX_CACHE" not in os.environ:
    os.environ["WAYVLA_ONNX_CACHE"] = tempfile.mkdtemp(prefix="wayvla-onnx-")
    atexit.register(shutil.rmtree, os.environ["WAYVLA_ONNX_CACHE"], True)
