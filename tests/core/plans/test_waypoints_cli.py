"""`wayvla-waypoints stats` and `plot` on synthetic episode bags."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np

from wayvla_core.data.episode import load_episode
from wayvla_core.data.windows import episode_waypoint_frames
from wayvla_core.profiles import get_profile
from wayvla_core.waypoints import gaps
from wayvla_core.waypoints_cli import main


def test_stats_rows_match_the_library(demo_dir: Path, capsys):
    assert main(["stats", str(demo_dir), "--per-episode"]) == 0
    out = capsys.readouterr().out
    P = get_profile("dual_arm")
    g = np.concatenate([gaps(episode_waypoint_frames(load_episode(b, P, cameras=()), P))
                        for b in sorted(demo_dir.iterdir()) if b.is_dir() and not b.name.startswith(".")])
    assert f"segments                              {len(g)}" in out
    assert f"segments at the cap D=32              {100 * np.mean(g == 32):.1f}%" in out
    assert "pick_0000: 90 steps" in out and "swap_0001: 120 steps" in out
    assert main(["stats", str(demo_dir), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["n_segments"] == len(g) and js["n_episodes"] == 2 and js["max_duration"] == 32


def test_stats_empty_dir_is_an_error(tmp_path: Path, capsys):
    assert main(["stats", str(tmp_path)]) == 1
    assert "no episode bags" in capsys.readouterr().err


def test_plot_writes_a_png(episode_bag: Path, tmp_path: Path, capsys):
    out = tmp_path / "fig" / "ep.png"
    assert main(["plot", str(episode_bag), "--out", str(out)]) == 0
    img = mpimg.imread(out)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert "waypoints" in capsys.readouterr().out
