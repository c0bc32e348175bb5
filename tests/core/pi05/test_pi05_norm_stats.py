"""Normalization from a pi0.5 checkpoint's own statistics: openpi's assets/<asset_id>/norm_stats.json (q01/q99) and
LeRobot's normalizer state, mapped to NormStats; a robot of another joint count is refused with a message that says
so."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from tests.support import pi05_fixtures as fx
from wayvla_core.checkpoint import (
    CheckpointError,
    NoNormStats,
    load_pi05_checkpoint,
    pi05_asset_ids,
    read_pi05_norm_stats,
)
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats


def test_openpi_stats_map_to_normstats_with_openpis_formula(openpi_dir: Path):
    ns, source, n = read_pi05_norm_stats(openpi_dir, "dual_arm")
    raw = json.loads((openpi_dir / "assets" / "wayvla_dual_arm" / "norm_stats.json").read_text())["norm_stats"]
    assert n == 16 and "wayvla_dual_arm/norm_stats.json ('actions')" in source
    assert np.allclose(ns.q01, raw["actions"]["q01"]) and np.allclose(ns.q99, raw["actions"]["q99"])
    x = np.random.default_rng(0).uniform(ns.q01, ns.q99, size=(5, 16))
    q01, q99 = np.asarray(raw["actions"]["q01"]), np.asarray(raw["actions"]["q99"])
    openpi = (x - q01) / (q99 - q01 + 1e-6) * 2.0 - 1.0  # openpi's transforms.Normalize, use_quantiles=True
    assert np.allclose(ns.normalize(x), openpi, atol=1e-9)
    m = load_pi05_checkpoint(openpi_dir, "dual_arm")
    assert np.allclose(m.norm_stats.q01, ns.q01) and any("normalization from" in line for line in m.load_report)
    assert np.allclose(m.planner.tok.stats.q99, ns.q99[:14])  # the waypoint bins use the same statistics


def test_lerobot_stats_come_from_the_normalizer_state(lerobot_dir: Path, tmp_path: Path):
    ns, source, n = read_pi05_norm_stats(lerobot_dir, "dual_arm")
    t = load_file(str(lerobot_dir / "policy_preprocessor_step_3_normalizer_processor.safetensors"))
    assert n == 16 and "action.q01 / action.q99" in source
    assert np.allclose(ns.q01, t["action.q01"].numpy()) and np.allclose(ns.q99, t["action.q99"].numpy())
    # no preprocessor state: the postprocessor's unnormalizer has the same action statistics
    d = fx.write_lerobot_dir(tmp_path / "post", seed=2)
    (d / "policy_preprocessor_step_3_normalizer_processor.safetensors").unlink()
    cfg = json.loads((d / "policy_preprocessor.json").read_text())
    del cfg["steps"][3]["state_file"]
    (d / "policy_preprocessor.json").write_text(json.dumps(cfg))
    ns2, source2, _ = read_pi05_norm_stats(d, "dual_arm")
    assert "postprocessor" in source2 and np.allclose(ns2.q01, ns.q01)


def test_a_robot_of_another_joint_count_is_refused(openpi_dir: Path, lerobot_dir: Path):
    for d in (openpi_dir, lerobot_dir):
        with pytest.raises(CheckpointError, match=r"the statistics have 16 dims, robot profile 'libero' has 7 joints "
                                                  r"\(6 \+ 1 grippers: x, y, z, rx, ry, rz, gripper\).*wayvla-train"):
            load_pi05_checkpoint(d, "libero")
    with pytest.raises(ValueError, match="has 14 dims.*'dual_arm' has 16 joints"):
        NormStats.for_profile(np.zeros(14), np.ones(14), get_profile("dual_arm"), "has 14 dims")


def test_asset_ids_pick_one_of_several_robots(tmp_path: Path):
    d = fx.write_openpi_dir(tmp_path / "multi", asset_ids=("trossen", "physical-intelligence/libero"))
    assert pi05_asset_ids(d) == ["physical-intelligence/libero", "trossen"]
    with pytest.raises(CheckpointError, match=r"several robots \(physical-intelligence/libero, trossen\); name one: "
                                              r"'.*#<asset_id>'"):
        read_pi05_norm_stats(d, "dual_arm")
    ns, source, _ = read_pi05_norm_stats(d, "dual_arm", "trossen")
    assert "assets/trossen/norm_stats.json" in source
    with pytest.raises(CheckpointError, match="no assets/droid/norm_stats.json; its asset ids: physical-intel"):
        read_pi05_norm_stats(d, "dual_arm", "droid")


def test_missing_or_non_quantile_stats_are_named(tmp_path: Path):
    d = fx.write_openpi_dir(tmp_path / "base", asset_ids=())
    with pytest.raises(NoNormStats, match="no assets/<asset_id>/norm_stats.json.*fine-tune on your robot's bags"):
        load_pi05_checkpoint(d, "dual_arm")
    m = load_pi05_checkpoint(d, "dual_arm", require_stats=False)  # a base checkpoint about to be fine-tuned
    assert any("joint limits" in line for line in m.load_report)
    f = d / "assets" / "aloha" / "norm_stats.json"
    f.parent.mkdir(parents=True)
    s = fx.robot_stats(16)
    f.write_text(json.dumps({"norm_stats": {"actions": {"mean": s["mean"], "std": s["std"]}}}))
    with pytest.raises(CheckpointError, match=r"'actions' has no q01/q99 \(only mean, std\): pi0.5 normalizes by "
                                              "quantiles"):
        read_pi05_norm_stats(d, "dual_arm")
    lr = fx.write_lerobot_dir(tmp_path / "lr", stats=False)
    with pytest.raises(NoNormStats, match="no action statistics"):
        read_pi05_norm_stats(lr, "dual_arm")
    lr = fx.write_lerobot_dir(tmp_path / "lr_meanstd")
    f = lr / "policy_preprocessor_step_3_normalizer_processor.safetensors"
    save_file({k: v for k, v in load_file(str(f)).items() if not k.endswith((".q01", ".q99"))}, str(f))
    (lr / "policy_postprocessor_step_0_unnormalizer_processor.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"action statistics \[.*'action.mean'.*\] but no action.q01"):
        read_pi05_norm_stats(lr, "dual_arm")


def test_bad_statistics_files_are_named(tmp_path: Path):
    d = fx.write_openpi_dir(tmp_path / "bad")
    f = d / "assets" / "wayvla_dual_arm" / "norm_stats.json"
    f.write_text("{not json")
    with pytest.raises(CheckpointError, match=r"norm_stats.json is corrupted \(not valid JSON"):
        read_pi05_norm_stats(d, "dual_arm")
    s = fx.robot_stats(16)
    f.write_text(json.dumps({"norm_stats": {"actions": {**s, "q99": (np.asarray(s["q01"]) - 1).tolist()}}}))
    with pytest.raises(CheckpointError, match=r"norm_stats.json \('actions'\): normalization statistics need q99 >= "
                                              "q01"):
        read_pi05_norm_stats(d, "dual_arm")
    lr = fx.write_lerobot_dir(tmp_path / "lr")
    (lr / "policy_preprocessor_step_3_normalizer_processor.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="normalizer_processor.safetensors is corrupted"):
        read_pi05_norm_stats(lr, "dual_arm")
    assert torch.is_tensor(load_file(str(lr / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"))[
        "action.q01"])
