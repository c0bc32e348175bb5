"""wayvla-plan-accuracy: the first plan against the oracle and a layout-blind baseline, and layout sensitivity."""

from __future__ import annotations

import numpy as np
import pytest

from wayvla_core.profiles import get_profile
from wayvla_eval.plan_accuracy import accuracy, main


def _res(policy: np.ndarray, oracle: np.ndarray, swapped: np.ndarray) -> dict:
    return {"oracle": oracle, "policy": policy, "swapped": swapped, "tasks": ["t"] * len(oracle)}


def test_metrics_on_known_plans():
    rng = np.random.default_rng(0)
    oracle = np.concatenate([rng.normal(0, 0.05, (6, 8, 2, 3)), rng.uniform(-np.pi, np.pi, (6, 8, 2, 1))], -1)
    moved = oracle.copy()
    moved[..., :3] += 0.01
    perfect = accuracy(_res(oracle.copy(), oracle, moved))
    assert perfect["ratio"] == 0.0 and np.all(perfect["error_m"] == 0.0) and np.all(perfect["yaw_rad"] == 0.0)
    assert perfect["sensitivity_m"] == pytest.approx(np.sqrt(3) * 0.01)
    blind_plan = np.broadcast_to(oracle.mean(0, keepdims=True), oracle.shape).copy()
    blind_plan[..., 3] = np.angle(np.exp(2j * oracle[..., 3]).mean(0)) / 2
    blind = accuracy(_res(blind_plan, oracle, blind_plan))  # one plan for every scene
    assert blind["ratio"] == pytest.approx(1.0) and blind["sensitivity_m"] == 0.0
    assert np.allclose(blind["error_m"], blind["blind_m"]) and np.allclose(blind["yaw_rad"], blind["yaw_blind_rad"])
    # the gripper closes the same way after a half turn: no yaw error; a quarter turn off is the largest
    turned = oracle.copy()
    turned[..., 3] += np.pi
    assert np.allclose(accuracy(_res(turned, oracle, turned))["yaw_rad"], 0.0, atol=1e-9)
    turned[..., 3] = oracle[..., 3] - np.pi / 6
    turned[:, :, 1, 3] = oracle[:, :, 1, 3] + np.pi / 2  # the worse arm counts
    assert np.allclose(accuracy(_res(turned, oracle, turned))["yaw_rad"], np.pi / 2)


def test_cli_prints_the_figures(capsys):
    assert main(["--checkpoint", "random:tiny", "--seeds", "2", "--image-size", "64"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("first plan error / layout-blind error: ")
    assert any(line.startswith("layout sensitivity") and line.endswith(" cm") for line in out)
    blocks = get_profile("dual_arm").max_blocks
    assert sum(line.startswith("block ") and "TCP error" in line for line in out) == blocks
    assert sum(line.startswith("block ") and line.endswith(" deg)") and "closing-yaw" in line for line in out) == blocks
    with pytest.raises(SystemExit):
        main(["--checkpoint", "random:tiny", "--seeds", "1"])
    assert main(["--checkpoint", "random:tiny", "--seeds", "2", "--seed-start", "9000", "--image-size", "64",
                 "--value-bins", "median"]) == 0
    assert "value bins median" in capsys.readouterr().out
