"""wayvla-plan-accuracy: the first plan against the oracle and a layout-blind baseline, and layout sensitivity."""

from __future__ import annotations

import numpy as np
import pytest

from wayvla_core.profiles import get_profile
from wayvla_sim_bridge.plan_accuracy import accuracy, main


def _res(policy: np.ndarray, oracle: np.ndarray, swapped: np.ndarray) -> dict:
    return {"oracle": oracle, "policy": policy, "swapped": swapped, "tasks": ["t"] * len(oracle)}


def test_metrics_on_known_plans():
    rng = np.random.default_rng(0)
    oracle = rng.normal(0, 0.05, (6, 8, 2, 3))
    perfect = accuracy(_res(oracle.copy(), oracle, oracle + 0.01))
    assert perfect["ratio"] == 0.0 and np.all(perfect["error_m"] == 0.0)
    assert perfect["sensitivity_m"] == pytest.approx(np.sqrt(3) * 0.01)
    blind_plan = np.broadcast_to(oracle.mean(0, keepdims=True), oracle.shape).copy()
    blind = accuracy(_res(blind_plan, oracle, blind_plan))  # one plan for every scene
    assert blind["ratio"] == pytest.approx(1.0) and blind["sensitivity_m"] == 0.0
    assert np.allclose(blind["error_m"], blind["blind_m"])


def test_cli_prints_the_figures(capsys):
    assert main(["--checkpoint", "random-tiny", "--seeds", "2", "--image-size", "64"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("first plan error / layout-blind error: ")
    assert any(line.startswith("layout sensitivity") and line.endswith(" cm") for line in out)
    assert sum(line.startswith("block ") for line in out) == get_profile("dual_arm").max_blocks
    with pytest.raises(SystemExit):
        main(["--checkpoint", "random-tiny", "--seeds", "1"])
