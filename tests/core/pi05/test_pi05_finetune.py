"""Command 2 of docs/real_robot.md's "Starting from a pi0.5 checkpoint": `wayvla-train` fine-tunes an openpi pi0.5
directory (the reduced fixture) on rosbag2 demonstrations of the recorder's layout with the paper's recipe (CE +
λ·FM, knowledge insulation, LoRA r = 16), for 2 steps of tiny batches; the output directory then serves as a policy
spec and plans. A LeRobot directory fine-tunes the same way, keeping its own statistics (--init-stats)."""

from __future__ import annotations

import json
import re
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest

from wayvla_core import train as train_mod
from wayvla_core.policy_spec import load_policies
from wayvla_core.training.config import ConfigError, TrainConfig, config_from_flags
from wayvla_core.training.model import lora_rank, model_config, pi05_start
from wayvla_core.types import Observation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plans"))
from plans_synthetic import write_episode_bag  # noqa: E402

DOC = Path(__file__).resolve().parents[3] / "docs" / "real_robot.md"
# the user's paths in the docs' command -> the test's
USER_PATHS = ("/ckpt/pi05_base_pytorch", "/ckpt/paligemma_tokenizer.model", "bags/", "ckpt/mine")
TINY = ["--steps", "2", "--batch-planner", "2", "--batch-expert", "2", "--val-batches", "1", "--threads", "2"]


def doc_finetune_command() -> list[str]:
    """The `wayvla-train` command (with its continuation lines) of the section's bash block."""
    section = DOC.read_text().split("## Starting from a pi0.5 checkpoint", 1)[1]
    block = section.split("```bash", 1)[1].split("```", 1)[0]
    m = re.search(r"^wayvla-train .*?(?<!\\)$", block.replace("\\\n", " \\\n"), flags=re.M | re.S)
    assert m, block
    return shlex.split(m.group(0).replace("\\\n", " "))


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bags")
    for seed in (0, 1):  # one trains, one is held out
        write_episode_bag(root, "pick", seed, n_steps=40, instruction="pick up the banana")
    return root


def test_the_docs_finetune_command_runs_on_the_fixture_and_the_result_plans(openpi_dir: Path, sp_model: Path,
                                                                         bags: Path, tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture):
    out = tmp_path / "mine"
    cmd = doc_finetune_command()
    assert cmd[0] == "wayvla-train" and all(p in cmd for p in USER_PATHS), cmd
    ours = dict(zip(USER_PATHS, (str(openpi_dir), str(sp_model), str(bags), str(out)), strict=True))
    argv = [ours.get(a, a) for a in cmd[1:]]
    cfg = config_from_flags(argv)  # the recipe as the docs spell it
    assert (cfg.model.fm_weight, cfg.trainable.knowledge_insulation, cfg.trainable.lora_rank) == (1.7, True, 16)
    assert train_mod.main([*argv, *TINY]) == 0
    text = capsys.readouterr().out
    assert "config pi05-reduced for robot dual_arm (cameras external, left_wrist, right_wrist)" in text
    assert "wayvla-train: planner: copied 43 tensors" in text and "exactly that padding" in text
    assert "LoRA rank 16; trainable" in text
    meta = json.loads((out / "config.json").read_text())["metadata"]
    assert meta["step"] == 2 and meta["config"] == "pi05-reduced" and meta["lora_rank"] == 16
    assert meta["init_pi05"]["kind"] == "openpi" and not meta["init_pi05"]["stats_kept"]
    assert meta["train_config"]["trainable"]["knowledge_insulation"] is True
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    steps = [r for r in log if "ce" in r]
    assert [r["step"] for r in steps] == [1, 2] and all(np.isfinite([r["ce"], r["fm"]]).all() for r in steps)
    assert any("val_loss" in r for r in log)

    made = load_policies(str(out), ("planner", "executor"), profile="dual_arm")  # policy spec = the directory
    planner, executor = made["planner"], made["executor"]
    m = planner.model
    assert m.cfg.name == "pi05-reduced" and m.cfg.image_size == 224 and type(m.planner.text_tokenizer).__name__ == \
        "SentencePieceTokenizer"
    obs = Observation({c: np.full((48, 64, 3), 90, np.uint8) for c in m.cfg.cameras},
                      m.norm_stats.q01 * 0.5 + m.norm_stats.q99 * 0.5, "pick up the banana")
    plan = planner.plan(obs)
    assert plan.decoder == "block_ar" and 1 <= plan.backbone_passes <= 8
    if plan.waypoints:
        assert executor.actions(obs, None, obs.state, plan.waypoints[0]).shape[1] == 16


def test_a_lerobot_directory_fine_tunes_keeping_its_statistics(lerobot_dir: Path, bags: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture):
    """The tokenizer found as the nodes find it ($WAYVLA_PALIGEMMA_TOKENIZER here); --init-stats keeps LeRobot's
    action.q01 / q99 (the bags' statistics would differ); LoRA's default rank on a pi0.5 model is 16."""
    from wayvla_core.checkpoint import read_pi05_norm_stats

    out = tmp_path / "mine"
    argv = ["--config", "pi05", "--init-pi05", str(lerobot_dir), "--init-stats", "--profile", "dual_arm",
            "--data", str(bags), "--out", str(out), *TINY, "--steps", "1"]
    assert train_mod.main(argv) == 0
    assert "normalization from" in capsys.readouterr().out
    meta = json.loads((out / "config.json").read_text())
    assert meta["metadata"]["init_pi05"]["stats_kept"] and meta["metadata"]["lora_rank"] == 16
    theirs, _, _ = read_pi05_norm_stats(lerobot_dir, "dual_arm")
    assert np.allclose(meta["norm_stats"]["q01"], theirs.q01) and np.allclose(meta["norm_stats"]["q99"], theirs.q99)


def test_the_pi05_init_is_checked_before_a_run(openpi_dir: Path, bags: Path, tmp_path: Path):
    from tests.support import pi05_fixtures as fx

    base = ["--data", str(bags), "--out", str(tmp_path / "o")]
    with pytest.raises(ConfigError, match="--init-pi05 builds the model the checkpoint's shapes spell: pass "
                                          "--config pi05, not --config small"):
        config_from_flags([*base, "--init-pi05", str(openpi_dir)])
    with pytest.raises(ConfigError, match="--init-pi05-asset picks the statistics"):
        config_from_flags([*base, "--init-pi05-asset", "droid"])
    multi = fx.write_openpi_dir(tmp_path / "multi", asset_ids=("trossen", "wayvla_dual_arm"))
    cfg = config_from_flags([*base, "--config", "pi05", "--init-pi05", str(multi)])
    with pytest.raises(ConfigError, match=r"several robots \(trossen, wayvla_dual_arm\); name this robot's with "
                                          "--init-pi05-asset ASSET_ID"):
        pi05_start(cfg)
    for argv in (["--init-pi05", str(multi), "--init-pi05-asset", "wayvla_dual_arm"],
                 ["--init-pi05", f"{multi}#wayvla_dual_arm"]):
        cfg = config_from_flags([*base, "--config", "pi05", *argv, "--cameras", "external", "left_wrist"])
        start = pi05_start(cfg)
        mcfg = model_config(cfg, start)
        assert (mcfg.name, mcfg.cameras, mcfg.image_size) == ("pi05-reduced", ("external", "left_wrist"), 224)
        assert lora_rank(cfg, mcfg) == 16 and "wayvla_dual_arm" in " ".join(start.notes)
    assert lora_rank(TrainConfig(), model_config(TrainConfig())) == 0
    assert train_mod.main([*base, "--config", "pi05", "--init-pi05", str(tmp_path / "none")]) == 2
