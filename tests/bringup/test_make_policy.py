"""`make policy` end to end in a shortened form (bringup_scripts/make_policy.py: the whole registry with every stage's
steps and demo counts scaled down, tiny config): demos by rule into one store -> the three variants side by side ->
the default's further training -> the fine-tuning stages (a stopped schedule, a resumed longer one) -> the vision
chain on labelled layouts -> the focus stages, their mean, its fp16 export trained on pepper_banana alone -> that
run's export trained on the three tasks -> that one's on twice pepper_swap's demos -> that one's with its layouts'
reset plans too -> its encoder retrained on labelled layouts and the policy's line on it to the bundle (the other
stages after visfz_mt2 beside it) -> the bundle's fp16 export with its provenance from the stage objects; a second
run redoes nothing; a stage that fails fails the command, naming it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from wayvla_core.checkpoint import read_config
from wayvla_core.data.layouts import load_plans
from wayvla_core.training import recipes

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bringup_scripts" / "make_policy.py"
VARIANTS = ("token_ar_suffix", "block_ar_suffix", "block_ar_ngm")
STEPS, DEMOS = 0.001, 0.005  # 2200 steps -> 3, 3900 -> 4; 128 demos per task -> 1, 256 -> 2, 512 -> 3
SHORT = ["--scale-steps", str(STEPS), "--scale-demos", str(DEMOS), "--config", "tiny", "--batch-planner", "2",
         "--batch-expert", "2", "--image-size", "32"]


def make_policy(tmp: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(SCRIPT), "--all", "--data", str(tmp / "demos"), "--runs", str(tmp / "runs"),
           "--export-to", str(tmp / "default"), *SHORT]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=800, stdin=subprocess.DEVNULL)


def names(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))


def meta(tmp: Path, run: str) -> dict:
    return read_config(tmp / "runs" / run)["metadata"]


@pytest.mark.integration
@pytest.mark.timeout(900)  # every stage of the registry as a tiny run, with its data, then all of it again (kept)
def test_make_policy_runs_the_registry_and_exports_the_default(tmp_path: Path) -> None:
    r = make_policy(tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    store = tmp_path / "demos"  # every stage's demos by rule in one store: real directories, no links
    takeovers = "takeovers_visfz_mt2_pepper_swap_6000_2_130-320"  # 400 seeds scaled; their own directory
    detours = "detours_0.5_0.02_0.06"  # the detoured demos' own directory
    grasp_detours = "grasp_detours_0.5_0.02_0.06"  # the demos whose approaches are detoured: another
    assert names(store) == [detours, grasp_detours] + [f"{t}_{s:04d}" for t in recipes.TASKS
                                                       for s in (100, 101, 102)] + [takeovers]
    done = json.loads((store / takeovers / "takeovers_done.json").read_text())
    assert done["rule"] == "pepper_swap:2:6000:visfz_mt2:130:320" and done["policy_export"].endswith("visfz_mt2_fp16")
    assert not any(p.is_symlink() for p in store.iterdir())
    all_tasks = "-".join(recipes.TASKS)  # 8000 per task scaled, at the tiny config's size
    assert (store / f"layouts_{all_tasks}_40_s30000_28px.npz").is_file()
    variants = {v: meta(tmp_path, v) for v in VARIANTS}
    assert {(m["decoder"], m["conditioning"]) for m in variants.values()} == {
        ("token_ar", "suffix"), ("block_ar", "suffix"), ("block_ar", "ngm")}
    assert {m["step"] for m in variants.values()} == {3} and {m["data_seed"] for m in variants.values()} == {0}
    assert {len(m["episodes"]) for m in variants.values()} == {3}  # 1 per task
    default = meta(tmp_path, "block_ar_ngm_default")
    assert default["step"] == 3 and len(default["episodes"]) == 6 and default["parent"] == "block_ar_ngm"
    # the fine-tuning stages: the first from the fp16 export of the default's run, the second's schedule stopped
    assert read_config(tmp_path / "runs" / "block_ar_ngm_default_fp16")["dtype"] == "float16"
    visobj = meta(tmp_path, "visobj")
    assert visobj["train_config"]["init"]["checkpoint"].endswith("block_ar_ngm_default_fp16")
    firstwin = meta(tmp_path, "firstwin")
    assert firstwin["step"] == 2 and firstwin["segment"] == "3@2" and firstwin["schedule"] == "1 3@2"
    selffeed = meta(tmp_path, "selffeed")
    assert selffeed["step"] == 4 and selffeed["segment"] == "4" and selffeed["command"].startswith("wayvla-train ")
    # the vision chain: 3 demos per task, the encoder alone on the layouts, then the rest on it
    vision = meta(tmp_path, "vision")
    assert vision["step"] == 5 and vision["train_config"]["trainable"]["vision_only"]
    assert not any("ce" in json.loads(line) for line in (tmp_path / "runs" / "vision" / "train_log.jsonl")
                   .read_text().splitlines())
    assert meta(tmp_path, "visfz_sf2")["data_seed"] == 1  # another batch order
    # the focus stages: pepper_banana's 3 demos and pepper_swap's first 2, no shelf_placement
    pb = meta(tmp_path, "visfz_pb")
    assert pb["episodes"] == ["pepper_banana_0100", "pepper_banana_0101", "pepper_banana_0102",
                              "pepper_swap_0100", "pepper_swap_0101"]
    avg = meta(tmp_path, "visfz_pb_avg")
    assert avg["stage"] == "visfz_pb_avg" and avg["average_of"] == ["visfz_pb", "visfz_pb2"]
    assert [r["step"] for r in avg["averaged_from"]] == [2, 2] and avg["averaged_from"][1]["data_seed"] == 1
    # then its fp16 export on pepper_banana's demos alone (the specialist)
    assert read_config(tmp_path / "runs" / "visfz_pb_avg_fp16")["dtype"] == "float16"
    spec = meta(tmp_path, recipes.SPECIALIST)
    assert spec["train_config"]["init"]["checkpoint"].endswith("visfz_pb_avg_fp16") and spec["data_seed"] == 2
    assert spec["episodes"] == ["pepper_banana_0100", "pepper_banana_0101", "pepper_banana_0102"]
    # then the specialist's fp16 export on all three tasks (a shortened recipe re-runs the chain instead of taking
    # the committed bundles from git), then that run's export on twice pepper_swap's demos, then that one's export
    # with the reset plans, then the retrained encoder's line to the bundle
    mt = meta(tmp_path, recipes.MULTITASK)
    assert mt["train_config"]["init"]["checkpoint"].endswith(f"{recipes.SPECIALIST}_fp16") and mt["data_seed"] == 3
    assert mt["episodes"] == [f"{t}_{s:04d}" for t in recipes.TASKS for s in (100, 101)] and mt["step"] == 2
    cfg = read_config(tmp_path / "default")
    m = cfg["metadata"]
    assert cfg["dtype"] == "float16" and (m["decoder"], m["conditioning"]) == ("block_ar", "ngm")
    assert m["command"].startswith(f"wayvla-train {recipes.BUNDLE}") and m["exported_from"].endswith(recipes.BUNDLE)
    mt2 = meta(tmp_path, recipes.MULTITASK2)
    assert mt2["train_config"]["init"]["checkpoint"].endswith(f"{recipes.MULTITASK}_fp16") and mt2["data_seed"] == 4
    assert mt2["episodes"] == ["pepper_banana_0100", "pepper_banana_0101", "pepper_swap_0100", "pepper_swap_0101",
                               "pepper_swap_0102", "shelf_placement_0100"] and mt2["step"] == 2
    # the bundle: the retrained encoder's line, its last two stages one mix of both detours, run on run
    mix = meta(tmp_path, "visfz_mt2_rv_mix")
    assert m["train_config"]["init"]["checkpoint"].endswith("visfz_mt2_rv_mix") and m["data_seed"] == 19
    assert m["episodes"] == mix["episodes"] and m["step"] == 2 and m["train_config"]["data"]["plans"]
    assert {"pepper_swap_7000", "shelf_placement_7000", "pepper_banana_0100"} <= set(m["episodes"])
    short = {n: recipes.scaled(s, STEPS, DEMOS) for n, s in recipes.STAGES.items()}
    assert m["trained_from"] == recipes.history(recipes.BUNDLE, short)
    assert "selffeed 2 3 4; vision 5 on 3 demos per task" in m["trained_from"]
    assert m["demo_seeds"] == recipes.demo_seeds(short[recipes.BUNDLE]) and m["exported_by"] == "make policy"
    assert str(ROOT) + "/" not in json.dumps(m)  # repository-relative: the bundle is committed
    # the takeovers' stage: visfz_mt2's export (the policy the takeovers ran) on its demos and the takeovers kept
    dg = meta(tmp_path, "visfz_mt2_dg")
    assert dg["train_config"]["init"]["checkpoint"].endswith("visfz_mt2_fp16") and dg["data_seed"] == 5
    assert "pepper_swap takeovers of visfz_mt2's export on seeds 6000..6001" in dg["data"]
    assert len(dg["episodes"]) == 6 + done["kept"]
    # the detoured demos' stages: recorded with their drawn offsets, on the previous stage's export; the 2:1 mean
    # names visfz_mt2 twice
    dt2 = meta(tmp_path, "visfz_mt2_dt2")
    assert dt2["train_config"]["init"]["checkpoint"].endswith("visfz_mt2_dt_fp16") and dt2["data_seed"] == 7
    detoured = names(store / detours)  # episodes are known by their directories' names
    assert {"pepper_banana_7000", "pepper_swap_7000"} <= set(detoured) and set(detoured) <= set(dt2["episodes"])
    info = json.loads((store / detours / "pepper_swap_7000" / "episode.json").read_text())
    assert info["success"] and len(info["detours"]) == 2
    assert meta(tmp_path, "visfz_mt2_soup21")["average_of"] == ["visfz_mt2", "visfz_mt2", "visfz_mt2_dt2"]
    # shelf_placement's approach detours: recorded with --grasp-detours into their own directory
    sg = meta(tmp_path, "visfz_mt2_sg")
    assert names(store / grasp_detours) == ["shelf_placement_7000", "shelf_placement_7001"]  # 384 scaled
    assert {"shelf_placement_7000", "shelf_placement_7001"} <= set(sg["episodes"])
    assert sg["train_config"]["data"]["demos"][-1]["detour_at"] == "grasp"
    info = json.loads((store / grasp_detours / "shelf_placement_7000" / "episode.json").read_text())
    assert info["success"] and len(info["grasp_detours"]) == 2 and "detours" not in info
    # the reset plans' stage: its layouts' files written for the model's cameras and size, read as first windows
    rp = meta(tmp_path, recipes.RESETPLANS)
    files = [store / "plans_shelf_placement_10_s40000_28px_external-left_wrist.npz",
             store / "plans_pepper_banana-pepper_swap_3_s40000_28px_external-left_wrist.npz"]  # 2000, 500 scaled
    assert all(f.is_file() for f in files) and "the first plans of 10 layouts per task of shelf_placement" in rp["data"]
    assert len(load_plans(files[1])["seeds"]) == 6 and rp["train_config"]["data"]["plans"][0]["count"] == 10
    rp_ao = meta(tmp_path, "visfz_mt2_rp_ao")  # the same files, the read-out in the arms' order (their arm_objects)
    assert rp_ao["train_config"]["readouts"]["object_order"] == "arm" and rp_ao["data"] == rp["data"]
    assert rp_ao["train_config"]["init"]["checkpoint"].endswith(f"{recipes.RESETPLANS}_fp16")
    # Table 4's twins of visfz_mt2_dtb: its init and data, suffix conditioning with the NGM route left out
    dtb = meta(tmp_path, "visfz_mt2_dtb")
    for dec in ("block_ar", "token_ar"):
        twin = meta(tmp_path, f"visfz_mt2_dtb_{dec}_suffix")
        tc = twin["train_config"]
        assert (tc["model"]["decoder"], tc["model"]["conditioning"], tc["init"]["drop_ngm"]) == (dec, "suffix", True)
        assert twin["episodes"] == dtb["episodes"] and tc["init"]["checkpoint"].endswith("visfz_mt2_fp16")
        assert not any(k.startswith("expert.ngm.") for k in load_file(
            tmp_path / "runs" / f"visfz_mt2_dtb_{dec}_suffix" / "model.safetensors"))
    # the multi-task recipe: the encoder alone, then the three variants on it, frozen (the suffix ones take the
    # encoder alone: an NGM route has no place in them)
    enc = {k: v for k, v in load_file(tmp_path / "runs" / "mt_vision" / "model.safetensors").items()
           if k.startswith("planner.vision.")}
    assert meta(tmp_path, "mt_vision")["train_config"]["trainable"]["vision_only"]
    for v in ("mt_block_ar_ngm", "mt_block_ar_suffix", "mt_token_ar_suffix"):
        w = load_file(tmp_path / "runs" / v / "model.safetensors")
        assert all(w[k].equal(t) for k, t in enc.items()), v
        assert meta(tmp_path, v)["train_config"]["init"]["encoder_only"] == (v != "mt_block_ar_ngm")
    # everything is done already: kept, not redone
    again = make_policy(tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count(" is done (") == len(recipes.STAGES) and "make policy: training" not in again.stdout
    # the plan read-out in the arms' order: each episode's arm_objects, recorded with it; where a store's files
    # predate them, make policy adds them (in each folder of episodes) before the stage trains
    ao = meta(tmp_path, "visfz_mt2_ao")["train_config"]
    assert ao["readouts"]["object_order"] == "arm" and ao["data"]["demos"] == sg["train_config"]["data"]["demos"]
    old = [store / "pepper_banana_0100" / "objects.json",
           store / grasp_detours / "shelf_placement_7000" / "objects.json"]
    recorded = [json.loads(f.read_text()) for f in old]
    assert all(set(o["arm_objects"]) == {"left", "right"} for o in recorded)
    for f, o in zip(old, recorded, strict=True):
        f.write_text(json.dumps({k: v for k, v in o.items() if k != "arm_objects"}))
    shutil.rmtree(tmp_path / "runs" / "visfz_mt2_ao")
    redo = make_policy(tmp_path)
    assert redo.returncode == 0, redo.stdout[-3000:] + redo.stderr[-3000:]
    assert [json.loads(f.read_text()) for f in old] == recorded
    # a stage that cannot train fails the whole command, naming it
    (tmp_path / "runs" / "block_ar_suffix" / "config.json").unlink()
    (tmp_path / "runs" / "block_ar_suffix" / "train_state.pt").write_text("not a saved state")
    bad = make_policy(tmp_path)
    assert bad.returncode != 0 and "block_ar_suffix failed" in bad.stderr


def test_recordings_are_split_so_every_recorder_stays_busy(tmp_path: Path) -> None:
    """One rule holding most of the missing demos (visfz_mt2: 512 of pepper_swap's) is split into seed ranges; the
    jobs cover exactly the missing demos, none more than an even share, the largest first (one recorder went on
    alone for 15 of 31 minutes when each rule was one job)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_policy", SCRIPT)
    mp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mp)
    stage = recipes.get_stage("visfz_mt2")
    present = {f"pepper_swap_{s:04d}" for s in range(150, 250)} | {f"shelf_placement_{s:04d}" for s in range(100, 228)}
    for name in present:
        (tmp_path / name).mkdir()
        (tmp_path / name / "metadata.yaml").write_text("{}")
    (tmp_path / "pepper_banana_0100").mkdir()  # an interrupted recording (no metadata.yaml) is missing
    jobs = mp.recording_jobs(stage, tmp_path, tmp_path / "runs", parallel=2)
    missing = {n for n in stage.config.data.episode_names() if n not in present}
    assert len(missing) == 256 + 412
    covered, sizes = set(), []
    for _, cmd, _ in jobs:
        task, n, start = cmd[cmd.index("--task") + 1], int(cmd[cmd.index("--episodes") + 1]), \
            int(cmd[cmd.index("--seed-start") + 1])
        assert "--skip-existing" in cmd and cmd[cmd.index("--out") + 1] == str(tmp_path)
        ours = {f"{task}_{s:04d}" for s in range(start, start + n)} - present
        assert not ours & covered
        covered |= ours
        sizes.append(len(ours))
    assert covered == missing and max(sizes) <= 334 and sizes == sorted(sizes, reverse=True)
    assert len(jobs) == 3  # pepper_swap in two ranges, pepper_banana in one, shelf_placement complete
    assert len(mp.recording_jobs(stage, tmp_path, tmp_path / "runs", parallel=1)) == 2  # one a rule
