"""`wayvla-vision-probe`: renders labelled layouts, trains each config's encoder with a linear read-out, and prints
the held-out position and yaw errors beside the layout-blind guess, per task; with ``--checkpoint``, reads every
camera through a saved policy's frozen encoder; bad arguments are refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.core.expert.test_policy_checkpoint import trained_like
from wayvla_core.checkpoint import load_checkpoint, save_checkpoint
from wayvla_eval.vision_probe import main, ridge_error


def test_probe_prints_each_configs_figures_per_task(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "probe.json"
    assert main(["--config", "tiny", "tiny_conv", "--task", "shelf_placement", "--per-task", "10", "--steps", "3",
                 "--batch", "4", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    for c in ("tiny", "tiny_conv"):
        assert any(ln.startswith(f"{c} shelf_placement objects position error: ") and "(blind " in ln for ln in lines)
        assert any(ln.startswith(f"{c} shelf_placement goals position error: ") for ln in lines)
        assert any(ln.startswith(f"{c} shelf_placement yaw error: ") for ln in lines)
    res = json.loads(out.read_text())["results"]
    assert [r["config"] for r in res] == ["tiny", "tiny_conv"] and res[1]["tokens"] == 16
    objects, blind = res[0]["tasks"]["shelf_placement"]["objects"]
    assert objects > 0 and blind > 0  # errors in cm against the training mean's


def test_probe_refuses_pi05_and_unknown_configs(capsys: pytest.CaptureFixture) -> None:
    assert main(["--config", "pi05"]) == 2
    assert main(["--config", "huge"]) == 2
    assert "one of" in capsys.readouterr().err


def test_ridge_read_out_finds_a_linear_code_and_not_noise() -> None:
    rng = np.random.default_rng(0)
    y = rng.uniform(-0.15, 0.15, (200, 3, 2))  # three objects' x, y (m)
    code = y.reshape(200, -1) @ rng.normal(size=(6, 64)) + 0.001 * rng.normal(size=(200, 64))
    test = np.arange(200) % 5 == 0
    err, _ = ridge_error(code, y, test)
    noise, _ = ridge_error(rng.normal(size=(200, 64)), y, test)
    blind = np.sqrt(((y[test] - y[~test].mean(0)) ** 2).sum(-1).mean()) * 100
    assert err < 0.1 * blind and noise > 0.9 * blind


def test_checkpoint_probe_reads_every_camera_of_a_saved_policy(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    save_checkpoint(tmp_path / "ckpt", trained_like(seed=0))
    out = tmp_path / "probe.json"
    assert main(["--checkpoint", str(tmp_path / "ckpt"), "--task", "shelf_placement", "--per-task", "15",
                 "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    for cam in ("external", "left_wrist", "right_wrist", "all"):
        assert any(ln.startswith(f"shelf_placement {cam} objects position error: ") for ln in lines), lines
    fed = [ln.split()[1] for ln in lines if ln.endswith("fed to the model")]
    assert fed == list(load_checkpoint(tmp_path / "ckpt").cfg.cameras)
    res = json.loads(out.read_text())["results"]["shelf_placement"]
    assert res["blind"] > 0 and all(res[c][0] > 0 for c in ("external", "all"))


def test_checkpoint_probe_refuses_a_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["--checkpoint", str(tmp_path / "none"), "--task", "shelf_placement", "--per-task", "10"]) == 2
    assert "none" in capsys.readouterr().err


def test_plan_probe_reads_the_first_plan_block_for_objects_targets_and_each_arms_target(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``--plan``: the planner's first-block hidden state at each layout's reset (what decides the first waypoints)
    probed for every object, the targets as named and each arm's target (the scripted expert's choice)."""
    from wayvla_core.profiles import get_profile
    from wayvla_eval.vision_probe import plan_features
    from wayvla_sim.rollout import expert_objects
    from wayvla_sim.sim import DualArmSim

    save_checkpoint(tmp_path / "ckpt", trained_like(seed=0))
    out = tmp_path / "plan.json"
    assert main(["--checkpoint", str(tmp_path / "ckpt"), "--plan", "--task", "shelf_placement", "--per-task", "12",
                 "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    for what in ("every object and goal", "the targets as named", "each arm's target"):
        assert any(ln.startswith(f"shelf_placement plan block, {what}: ") and "(blind " in ln for ln in lines), lines
    res = json.loads(out.read_text())["results"]["shelf_placement"]
    assert set(res) == {"scene", "named", "arms"} and all(r[0] > 0 and r[2] > 0 for r in res.values())
    # the labels: each arm's target is the expert's (left first), the named ones in the instruction's order
    model = load_checkpoint(tmp_path / "ckpt").float()
    x, ys = plan_features("shelf_placement", [100, 101], model)
    L, W = model.planner.L, model.cfg.backbone.width
    assert x.shape == (2, L * W) and ys["scene"].shape == (2, 6, 2) and ys["arms"].shape == (2, 2, 2)
    sim = DualArmSim(image_size=16, cameras=())
    for i, seed in enumerate((100, 101)):
        sim.reset("shelf_placement", seed)
        arms = expert_objects(sim, "shelf_placement", get_profile("dual_arm"))
        assert np.allclose(ys["arms"][i], [sim.data.body(arms[a]).xpos[:2] for a in ("left", "right")], atol=1e-6)
        named = [f"{c}_block" for c in sim.task.layout["active"]]
        assert np.allclose(ys["named"][i], [sim.data.body(n).xpos[:2] for n in named], atol=1e-6)
    assert main(["--plan", "--task", "shelf_placement"]) == 2
    assert "needs --checkpoint" in capsys.readouterr().err
