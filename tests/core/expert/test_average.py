"""`wayvla-average`: the mean of fine-tuned checkpoints' weights, and the runs it refuses to average."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.core.expert.test_policy_checkpoint import observation, trained_like
from wayvla_core.average import main as average_main
from wayvla_core.checkpoint import load_checkpoint, save_checkpoint
from wayvla_core.policy import Planner, random_init


def test_the_average_is_the_elementwise_mean_and_plans(tmp_path: Path) -> None:
    a, b = trained_like(seed=0), trained_like(seed=1)
    save_checkpoint(tmp_path / "a", a, metadata={"command": "wayvla-train a", "step": 5, "decoder": "token_ar"})
    save_checkpoint(tmp_path / "b", b, metadata={"command": "wayvla-train b", "step": 3, "decoder": "block_ar"})
    assert average_main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "avg"), "--fp16"]) == 0
    cfg = json.loads((tmp_path / "avg" / "config.json").read_text())
    assert cfg["dtype"] == "float16"
    meta = cfg["metadata"]
    assert [(m["command"], m["step"]) for m in meta["averaged_from"]] == [("wayvla-train a", 5), ("wayvla-train b", 3)]
    assert meta["decoder"] == "block_ar" and "step" not in meta  # the last stage's switches, no step of its own
    avg = load_checkpoint(tmp_path / "avg")
    sa, sb, sm = a.state_dict(), b.state_dict(), avg.state_dict()
    differing = [k for k in sa if sa[k].is_floating_point() and not torch.equal(sa[k], sb[k])]
    assert len(differing) > 10
    for k in differing:
        want = ((sa[k].float() + sb[k].float()) / 2).half().float()
        torch.testing.assert_close(sm[k].float(), want, atol=1e-3, rtol=1e-3)
    plan = Planner(avg).plan(observation(avg))
    assert 1 <= plan.backbone_passes <= 8 and all(np.all(np.isfinite(w.q)) for w in plan.waypoints)


def test_runs_of_other_models_or_statistics_are_refused_and_nothing_is_written(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = trained_like(seed=0)
    save_checkpoint(tmp_path / "a", a)
    save_checkpoint(tmp_path / "stats", trained_like(seed=1))
    cfg = json.loads((tmp_path / "stats" / "config.json").read_text())
    cfg["norm_stats"]["q01"][0] -= 0.1  # trained on other demonstrations
    (tmp_path / "stats" / "config.json").write_text(json.dumps(cfg))
    save_checkpoint(tmp_path / "suffix", random_init("tiny", "dual_arm", conditioning="suffix"))
    for other, section in (("stats", "norm_stats"), ("suffix", "model")):
        out = tmp_path / f"avg_{other}"
        assert average_main([str(tmp_path / "a"), str(tmp_path / other), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"differ in config.json's '{section}'" in err and "fine-tuned from one another" in err
        assert not out.exists()
    assert average_main([str(tmp_path / "a"), "--out", str(tmp_path / "one")]) == 2
    assert "at least two" in capsys.readouterr().err
    assert average_main([str(tmp_path / "a"), str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert average_main([str(tmp_path / "a"), str(tmp_path / "a"), "--out", str(tmp_path / "a")]) == 2
    assert "is one of the inputs" in capsys.readouterr().err
