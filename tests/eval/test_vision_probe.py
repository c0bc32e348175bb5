"""`wayvla-vision-probe`: renders labelled layouts, trains each config's encoder with a linear read-out, and prints
the held-out position and yaw errors beside the layout-blind guess, per task; bad arguments are refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from wayvla_eval.vision_probe import main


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
