"""Fixtures of the plans tests: synthetic demonstration bags (see plans_synthetic.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from plans_synthetic import write_episode_bag


@pytest.fixture
def episode_bag(tmp_path: Path) -> Path:
    return write_episode_bag(tmp_path / "demos")


@pytest.fixture
def demo_dir(tmp_path: Path) -> Path:
    root = tmp_path / "demos"
    write_episode_bag(root, "pick", 0, n_steps=90)
    write_episode_bag(root, "swap", 1, n_steps=120)
    return root
