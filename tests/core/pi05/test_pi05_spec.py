"""A pi0.5 checkpoint directory as a policy spec (what ``checkpoint:=DIR`` of the nodes reads): the layout is
detected, the robot profile the caller passes is used, ``DIR#ASSET_ID`` picks a robot's statistics, and a directory
that is none of the known kinds is named for what it holds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.support import pi05_fixtures as fx
from wayvla_core.checkpoint import checkpoint_kind, load_checkpoint, save_checkpoint
from wayvla_core.policy import Executor, Planner
from wayvla_core.policy_spec import PolicySpecError, load_model, load_policies, parse
from wayvla_core.types import Observation


def test_the_spec_detects_the_layout(openpi_dir: Path, lerobot_dir: Path, tmp_path: Path):
    assert parse(str(openpi_dir)) == parse(str(openpi_dir)) and parse(str(openpi_dir)).kind == "pi05"
    assert (parse(str(openpi_dir)).layout, parse(str(lerobot_dir)).layout) == ("openpi", "lerobot")
    multi = fx.write_openpi_dir(tmp_path / "multi", asset_ids=("trossen", "wayvla_dual_arm"))
    spec = parse(f"{multi}#wayvla_dual_arm")
    assert (spec.kind, spec.path, spec.asset) == ("pi05", multi, "wayvla_dual_arm")
    with pytest.raises(PolicySpecError, match=r"several robots \(trossen, wayvla_dual_arm\); name one"):
        load_model(str(multi))
    model, meta = load_model(f"{multi}#wayvla_dual_arm")
    assert meta["asset_id"] == "wayvla_dual_arm" and meta["kind"] == "openpi"
    with pytest.raises(PolicySpecError, match="'#' must be followed by an asset id"):
        parse(f"{multi}#")


def test_unknown_directories_are_named_for_what_they_hold(tmp_path: Path):
    jax = tmp_path / "pi05_droid"
    (jax / "params").mkdir(parents=True)
    with pytest.raises(PolicySpecError, match="openpi JAX .orbax. checkpoint .params/.; convert it to PyTorch first "
                                              "with openpi's examples/convert_jax_model_to_pytorch.py"):
        parse(str(jax))
    run = tmp_path / "lerobot_run"
    (run / "pretrained_model").mkdir(parents=True)
    with pytest.raises(PolicySpecError, match="LeRobot training checkpoint; the policy is in .*pretrained_model"):
        parse(str(run))
    pi0 = tmp_path / "pi0"
    pi0.mkdir()
    (pi0 / "config.json").write_text(json.dumps({"type": "pi0"}))
    with pytest.raises(PolicySpecError, match="LeRobot 'pi0' policy; wayvla starts from pi0.5"):
        parse(str(pi0))
    other = tmp_path / "other"
    other.mkdir()
    (other / "weights.bin").write_bytes(b"")
    with pytest.raises(PolicySpecError, match=r"not a checkpoint directory wayvla knows.*It holds: weights.bin"):
        parse(str(other))
    with pytest.raises(PolicySpecError, match="is not a checkpoint directory"):
        parse(str(tmp_path / "missing#droid"))


def test_load_policies_on_a_pi05_directory_serve_a_plan(lerobot_dir: Path):
    made = load_policies(str(lerobot_dir), ("planner", "executor"), profile="dual_arm")
    planner, executor = made["planner"], made["executor"]
    assert isinstance(planner, Planner) and isinstance(executor, Executor) and executor.model is planner.model
    m = planner.model
    obs = Observation({c: np.full((32, 32, 3), 90, np.uint8) for c in m.cfg.cameras},
                      np.concatenate([np.zeros(14), [0.085, 0.085]]), "pick up the banana")
    plan = planner.plan(obs)
    assert plan.decoder == "block_ar" and plan.backbone_passes <= 8
    with pytest.raises(PolicySpecError, match="robot profile 'libero' has 7 joints"):
        load_policies(str(lerobot_dir), ("planner",), profile="libero")


def test_a_loaded_pi05_model_saves_as_a_wayvla_checkpoint_and_reloads(openpi_dir: Path, tmp_path: Path):
    """What fine-tuning writes: a wayvla checkpoint, with the tokenizer file recorded; it reloads to the same model."""
    model, _ = load_model(str(openpi_dir))
    out = save_checkpoint(tmp_path / "ft", model)
    assert checkpoint_kind(out) == "wayvla"
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["tokenizer"]["text"]["kind"] == "SentencePieceTokenizer" and cfg["model"]["name"] == "pi05-reduced"
    again = load_checkpoint(out)
    for k, v in model.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k
    assert float(again.expert.gate_offset) == 0.0 and again.expert.blocks[0].input_layernorm.gate_offset == 0.0
    assert parse(str(out)).kind == "path"
    with pytest.raises(PolicySpecError, match="names an openpi asset id"):
        parse(f"{out}#droid")


def test_python_m_checkpoint_checks_a_directory_for_a_robot(openpi_dir: Path, lerobot_dir: Path,
                                                            capsys: pytest.CaptureFixture):
    """The first command of docs/real_robot.md: point at a checkpoint, see what would load (shapes only)."""
    import os
    import subprocess
    import sys

    from wayvla_core.checkpoint import main

    ok = subprocess.run([sys.executable, "-m", "wayvla_core.checkpoint", str(openpi_dir), "--profile", "dual_arm"],
                        capture_output=True, text=True, env=dict(os.environ), timeout=240)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "planner: would copy 43 tensors" in ok.stdout and "exactly that padding" in ok.stdout
    assert f"ok: {openpi_dir} fits robot profile 'dual_arm'" in ok.stdout
    assert main([str(lerobot_dir), "--profile", "libero"]) == 2
    assert "robot profile 'libero' has 7 joints" in capsys.readouterr().err
    assert main([str(lerobot_dir), "--profile", "dual_arm", "--load"]) == 0
    assert "planner: copied 43 tensors" in capsys.readouterr().out
