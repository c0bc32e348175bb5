"""`make policy`'s script end to end in a shortened form (tiny config, one demo per task, two steps per variant):
demos -> three side-by-side training runs with the same seed and steps -> the default's further training on more
demos -> its fine-tuning stages (a stopped schedule, a resumed longer one), the vision chain and the pepper_banana
focus stages -> the mean of the last two, its fp16 export trained on pepper_banana alone -> that run's fp16
export; a second run reuses everything; a failing variant
fails the script loudly."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from wayvla_core.checkpoint import read_config

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bringup_scripts" / "make_policy.sh"
VARIANTS = ("token_ar_suffix", "block_ar_suffix", "block_ar_ngm")


def make_policy(tmp: Path, **env: str) -> subprocess.CompletedProcess:
    e = dict(os.environ, CONFIG="tiny", EPISODES="1", STEPS="2", BATCH="2", IMAGE_SIZE="32",
             DATA=str(tmp / "demos"), RUNS=str(tmp / "runs"), EXPORT_TO=str(tmp / "default"),
             DEFAULT_EPISODES="2", DEFAULT_STEPS="3", DEFAULT_DATA=str(tmp / "demos2"),
             VISOBJ_SEGMENTS="2", FIRSTWIN_SEGMENTS="3@2", SELFFEED_SEGMENTS="2 3", VISION_EPISODES="3",
             VISION_DATA=str(tmp / "demos3"), LAYOUTS="60", LAYOUTS_FILE=str(tmp / "layouts.npz"),
             VISION_SEGMENTS="3", VISFZ_SEGMENTS="2", VISFZ_SF1_SEGMENTS="2", VISFZ_SF2_SEGMENTS="2",
             FOCUS_DATA=str(tmp / "focus"), VISFZ_PB_SEGMENTS="2", VISFZ_PB2_SEGMENTS="2",
             PBONLY_DATA=str(tmp / "pbonly"), VISFZ_PBONLY_SEGMENTS="2", **env)
    return subprocess.run(["bash", str(SCRIPT)], env=e, capture_output=True, text=True, timeout=600,
                          stdin=subprocess.DEVNULL)


@pytest.mark.integration
@pytest.mark.timeout(600)  # a dozen tiny training runs and their data, then all of it again (kept)
def test_make_policy_trains_three_variants_and_exports_the_default(tmp_path: Path) -> None:
    r = make_policy(tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert sorted(p.name for p in (tmp_path / "demos").iterdir() if not p.name.startswith(".")) == [
        "pepper_banana_0100", "pepper_swap_0100", "shelf_placement_0100"]
    metas = {v: read_config(tmp_path / "runs" / v)["metadata"] for v in VARIANTS}
    assert {(m["decoder"], m["conditioning"]) for m in metas.values()} == {
        ("token_ar", "suffix"), ("block_ar", "suffix"), ("block_ar", "ngm")}
    assert {m["step"] for m in metas.values()} == {2} and len({m["data_seed"] for m in metas.values()}) == 1
    # the default: block_ar_ngm trained 3 steps further on 2 demos per task (the first one linked, one more recorded)
    demos2 = sorted(p.name for p in (tmp_path / "demos2").iterdir() if not p.name.startswith("."))
    assert demos2 == [f"{t}_{s:04d}" for t in ("pepper_banana", "pepper_swap", "shelf_placement") for s in (100, 101)]
    assert (tmp_path / "demos2" / "pepper_banana_0100").is_symlink()
    assert read_config(tmp_path / "runs" / "block_ar_ngm_default")["metadata"]["step"] == 3
    # the stages: the first from the fp16 export of the default's run, the second's schedule stopped at step 2
    assert read_config(tmp_path / "runs" / "block_ar_ngm_default_fp16")["dtype"] == "float16"
    assert "block_ar_ngm_default_fp16" in read_config(tmp_path / "runs" / "visobj")["metadata"]["command"]
    firstwin = read_config(tmp_path / "runs" / "firstwin")["metadata"]
    assert firstwin["step"] == 2 and "--steps 3 --stop-at 2" in firstwin["command"]
    assert (tmp_path / "demos2" / "pepper_swap_0101" / "objects.json").is_file()
    assert "--resume" in read_config(tmp_path / "runs" / "selffeed")["metadata"]["command"]  # its resumed segment
    # the vision chain: 3 demos per task (the 2 linked), 60 layouts per task, the encoder alone, then the rest on it
    assert (tmp_path / "demos3" / "shelf_placement_0102" / "objects.json").is_file()
    assert (tmp_path / "demos3" / "pepper_banana_0101").is_symlink()
    vision = read_config(tmp_path / "runs" / "vision")["metadata"]
    assert vision["step"] == 3 and "--vision-only" in vision["command"] and "layouts.npz" in vision["command"]
    assert not any("ce" in r for r in map(json.loads, (tmp_path / "runs" / "vision" / "train_log.jsonl")
                                          .read_text().splitlines()))
    assert "--seed 1" in read_config(tmp_path / "runs" / "visfz_sf2")["metadata"]["command"]  # another batch order
    # the focus stage: pepper_banana's 3 demos and pepper_swap's first 1 (3 // 2), no shelf_placement
    assert sorted(p.name for p in (tmp_path / "focus").iterdir() if not p.name.startswith(".")) == [
        "pepper_banana_0100", "pepper_banana_0101", "pepper_banana_0102", "pepper_swap_0100"]
    assert str(tmp_path / "focus") in read_config(tmp_path / "runs" / "visfz_pb")["metadata"]["command"]
    assert "--seed 1" in read_config(tmp_path / "runs" / "visfz_pb2")["metadata"]["command"]
    # the mean of visfz_pb's and visfz_pb2's weights (wayvla-average)
    avg = read_config(tmp_path / "runs" / "visfz_pb_avg")["metadata"]
    assert "wayvla-average" in avg["command"]
    pb, pb2 = avg["averaged_from"]
    assert pb["checkpoint"].endswith("visfz_pb") and pb2["checkpoint"].endswith("visfz_pb2")
    assert pb["step"] == pb2["step"] == 2 and "visfz_sf2" in pb["command"] and "--seed 1" in pb2["command"]
    assert "--self-feed-prob 1.0" in pb2["command"] and "--freeze-vision" in pb2["command"]
    assert all(r["command"].split()[0].endswith(("train.py", "wayvla-train")) for r in (pb, pb2))
    # then its fp16 export on pepper_banana's demos alone (links), another batch order; that run is the bundle
    assert sorted(p.name for p in (tmp_path / "pbonly").iterdir() if not p.name.startswith(".")) == [
        "pepper_banana_0100", "pepper_banana_0101", "pepper_banana_0102"]
    assert read_config(tmp_path / "runs" / "visfz_pb_avg_fp16")["dtype"] == "float16"
    cfg = read_config(tmp_path / "default")
    meta = cfg["metadata"]
    assert cfg["dtype"] == "float16" and meta["conditioning"] == "ngm" and meta["decoder"] == "block_ar"
    assert meta["command"].startswith("wayvla-train") and meta["exported_from"].endswith("visfz_pbonly")
    assert "visfz_pb_avg_fp16" in meta["command"] and str(tmp_path / "pbonly") in meta["command"]
    assert "--seed 2" in meta["command"] and "--freeze-vision" in meta["command"] and meta["step"] == 2
    assert meta["trained_from"].startswith("block_ar_ngm after 2 steps on 1 demos per task, then 3 steps on 2")
    assert "selffeed 2 3" in meta["trained_from"]
    assert "vision 3; visfz 2; visfz_sf1 2; visfz_sf2 2" in meta["trained_from"]
    assert ("then on 3 pepper_banana and 1 pepper_swap demos: visfz_pb 2; visfz_pb2 2; the mean of visfz_pb's and "
            "visfz_pb2's weights; then its fp16 export on the 3 pepper_banana demos alone: visfz_pbonly 2") \
        in meta["trained_from"]
    assert meta["demo_seeds"].startswith("100..102") and meta["command"].startswith("wayvla-")
    assert str(ROOT) + "/" not in json.dumps(cfg["metadata"])  # repository-relative: the bundle is committed
    # everything is done already: kept, not redone
    again = make_policy(tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("already trained for 2 steps") == 3
    assert "block_ar_ngm_default already at step 3" in again.stdout
    assert again.stdout.count(" already at step ") == 12 and "make policy: training" not in again.stdout
    # a variant that cannot train fails the whole command, naming it
    bad = make_policy(tmp_path, VARIANTS="block_ar_ngm block_ar_bogus")
    assert bad.returncode != 0 and "block_ar_bogus failed" in bad.stderr
