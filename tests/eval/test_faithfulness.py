"""wayvla-faithfulness on random-init tiny models and synthetic held-out demonstrations (fast, CPU)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from wayvla_core.metrics import FrozenSegment
from wayvla_eval.evaluate import load_policy
from wayvla_eval.faithfulness import held_out_keys, main, make_act

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core" / "plans"))
from plans_synthetic import write_episode_bag  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("faith_demos")
    for task, seed, n in (("pick", 0, 90), ("swap", 1, 100)):
        write_episode_bag(root, task, seed, n_steps=n)
    return root


def test_table_with_suffix_reference_and_closed_loop(demos, capsys):
    argv = ["--checkpoint", "random:tiny:suffix", "--checkpoint", "random:tiny", "--data", str(demos),
            "--segments", "4", "--seeds", "1", "--step-budget", "30", "--workers", "1"]
    assert main([*argv, "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["segments"] == 4 and len(rep["segment_keys"]) == 4
    assert "all 2 episode(s)" in rep["segment_source"]  # random models record no held-out split
    suffix, ngm = rep["rows"]
    assert (suffix["system"], ngm["system"]) == ("Block-AR + suffix", "Block-AR + NGM")
    for r in rep["rows"]:
        assert r["B"] > 0 and np.isfinite([r["S_endpoint"], r["S_duration"], r["S_image"]]).all()
        assert len(r["per_segment"]["endpoint"]) == 4
        assert r["closed_loop"]["episodes"] == 1 and r["U_pp"] == r["SR_intact"] - r["closed_loop"]["SR_erased"]
    assert suffix["retention"] == pytest.approx(1.0)
    assert ngm["retention"] == pytest.approx(ngm["S_image"] / suffix["S_image"])
    assert main([*argv[:8], "--seeds", "0"]) == 0  # open loop only: the Table 4 layout with n/a closed-loop columns
    text = capsys.readouterr().out
    assert "S_endpoint (%)" in text and "Retention" in text and "U (pp)" in text
    assert "Block-AR + NGM" in text and "n/a" in text


def test_closed_loop_with_the_oracle_plans(demos, capsys):
    # U of the expert alone: the scripted expert's plans, intact and with every endpoint erased (q~ := s)
    argv = ["--checkpoint", "random:tiny", "--data", str(demos), "--segments", "2", "--seeds", "1",
            "--step-budget", "40", "--workers", "1", "--planner", "scripted", "--json"]
    assert main(argv) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["closed_loop"]["planner"] == "scripted"
    (row,) = rep["rows"]
    assert row["closed_loop"]["episodes"] == 1 and row["failures_intact"] == ["timeout"]


def test_fixed_noise_makes_the_study_repeatable_and_the_noise_matters(demos):
    _, executor, _ = load_policy("random:tiny:suffix")
    act = make_act(executor)
    from wayvla_core.data.dataset import DemoDataset
    from wayvla_eval.faithfulness import frozen_segments

    cfg = executor.model.cfg
    ds = DemoDataset(demos, kind="expert", image_size=cfg.image_size, cameras=cfg.cameras, progress=False)
    seg: FrozenSegment = frozen_segments(ds, [0])[0]
    eps = np.random.default_rng(0).standard_normal((32, 16)).astype(np.float32)
    a1 = act(seg, seg.waypoint, seg.images, eps)
    a2 = act(seg, seg.waypoint, seg.images, eps)  # the cached prefix gives the same actions as a fresh one
    fresh = executor.actions(executor_obs(seg), None, seg.state, seg.waypoint, noise=eps)
    np.testing.assert_allclose(a1, a2)
    np.testing.assert_allclose(a1, fresh, atol=1e-5)
    assert not np.allclose(a1, act(seg, seg.waypoint, seg.images, -eps))


def executor_obs(seg):
    from wayvla_core.types import Observation

    return Observation(seg.images, seg.state, seg.instruction)


def test_held_out_episodes_come_from_the_checkpoint(demos):
    from wayvla_core.data.dataset import DemoDataset

    ds = DemoDataset(demos, kind="expert", image_size=28, progress=False)
    names = [e.episode.name for e in ds.episodes]
    idx, why = held_out_keys(ds, [names[1]])
    assert idx and all(ds.index[j][0] == 1 for j in idx) and "recorded in the checkpoint" in why
    idx, why = held_out_keys(ds, ["not_here"])
    assert len(idx) == len(ds) and "not under --data" in why
