"""Fixtures of the expert/policy/training tests: a few synthetic demonstration bags (tests/core/plans helper)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plans"))
from plans_synthetic import write_episode_bag  # noqa: E402

torch.set_num_threads(1)  # tiny models: threads only add overhead on the shared 2-core machine


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("expert_demos")
    for task, seed, n in (("pick", 0, 90), ("swap", 1, 120), ("pick", 2, 100)):
        write_episode_bag(root, task, seed, n_steps=n)
    return root
