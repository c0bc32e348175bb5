"""Training as config objects: the config refuses what contradicts itself, flags and configs translate both ways,
the registry is a well-formed chain, and a stage runs its segments (resuming, skipping what is done) from its
parent's run or fp16 export, averages, and writes its provenance from the stage objects."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from wayvla_core.checkpoint import read_config
from wayvla_core.training import loop, recipes
from wayvla_core.training.config import (
    ConfigError,
    DataSpec,
    Demos,
    InitSpec,
    Layouts,
    ModelSpec,
    Optimizer,
    PlanLayouts,
    ReadOuts,
    Schedule,
    Takeovers,
    Trainable,
    TrainConfig,
    config_from_flags,
    to_flags,
)
from wayvla_core.training.recipes import Stage, segments
from wayvla_core.training.stages import export_dir, is_done, resolve, run_stage, segment_config


@pytest.mark.parametrize("flags, message", [
    (["--init-stats"], "--init-stats keeps the --init checkpoint's normalization"),
    (["--object-yaw-weight", "1"], "it needs --object-weight or --object-vision-weight"),
    (["--object-weight", "1", "--object-yaw-names", "a"], "--object-yaw-names picks the yaws"),
    (["--object-weight", "1", "--object-frames", "8"], "feeds the image-token read-out"),
    (["--object-first-block"], "--object-first-block moves the plan-position localization loss"),
    (["--object-order", "arm"], "--object-order arm is for the plan read-out alone"),
    (["--object-weight", "1", "--object-vision-weight", "1", "--object-order", "arm"],
     "the image tokens do not see the instruction"),
    (["--object-weight", "1", "--object-order", "sideways"], "--object-order must be one of"),
    (["--vision-only", "--object-vision-weight", "1"], "--vision-only trains the encoder"),
    (["--init-encoder-only"], "--init-encoder-only takes the vision encoder of --init"),
    (["--init", "x", "--freeze-vision", "--object-vision-weight", "1"], "--freeze-vision keeps --init's encoder"),
    (["--object-frames-pool", "p.npz"], "--object-frames-pool is where --object-frames' frames come from"),
    (["--self-feed-prob", "1.5"], "--self-feed-prob must be in [0, 1]"),
    (["--steps", "4", "--stop-at", "5"], "--stop-at 5 must be a step of the schedule"),
    (["--cameras", "external", "top"], "--cameras external top: each once"),
    (["--batch-planner", "0"], "--batch-planner must be >= 1"),
])
def test_a_config_that_contradicts_itself_is_refused_with_the_reason(flags: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        config_from_flags(flags)


def test_flags_and_configs_translate_both_ways() -> None:
    for stage in recipes.STAGES.values():
        for seg in stage.segments:
            cfg = segment_config(stage, seg, Path("runs"), Path("data/demos")).with_layout_files()
            assert config_from_flags(to_flags(cfg)) == replace(cfg, init=replace(cfg.init, parent=None, committed=None,
                                                                                  from_export=False)), stage.name
    cfg = config_from_flags(["--demos", "pepper_banana:3", "pepper_swap:2:200", "--data", "d", "--lr", "1e-3"])
    assert cfg.data.demos == (Demos("pepper_banana", 3, 100), Demos("pepper_swap", 2, 200))
    assert cfg.data.episode_names() == ["pepper_banana_0100", "pepper_banana_0101", "pepper_banana_0102",
                                        "pepper_swap_0200", "pepper_swap_0201"] and cfg.optim.lr == 1e-3
    assert cfg.with_(**{"schedule.steps": 10, "schedule.stop_at": 5}).schedule.end == 5  # checked together


def test_takeover_rules_read_their_episodes_off_the_disk_once_recorded(tmp_path: Path) -> None:
    """A takeover rule names seeds, not episodes (a seed keeps one only where the expert finished): its episodes
    are what its directory holds once recorded, in the order of their own names among the demos'."""
    cfg = config_from_flags(["--data", str(tmp_path), "--demos", "pepper_swap:2:100",
                             "--takeovers", "pepper_swap:3:6000:visfz_mt2:130:320"])
    rule = Takeovers("pepper_swap", 3, 6000, "visfz_mt2", (130, 320))
    assert cfg.data.takeovers == (rule,) and Takeovers.parse(str(rule)) == rule
    assert "pepper_swap takeovers of visfz_mt2's export on seeds 6000..6002" in cfg.data.describe()
    with pytest.raises(ConfigError, match="not recorded yet"):
        cfg.data.episode_dirs()
    out = tmp_path / rule.dir_name()
    for name in ("pepper_swap_6000_t257", "pepper_swap_6002_t131"):
        (out / name).mkdir(parents=True)
        (out / name / "metadata.yaml").write_text("")
    (out / "pepper_swap_6001_t200").mkdir()  # an interrupted recording's: no metadata.yaml
    (out / Takeovers.DONE).write_text("{}")
    assert [p.relative_to(tmp_path).as_posix() for p in cfg.data.episode_dirs()] == [
        "pepper_swap_0100", "pepper_swap_0101", f"{rule.dir_name()}/pepper_swap_6000_t257",
        f"{rule.dir_name()}/pepper_swap_6002_t131"]
    for bad in ("pepper_swap:3:6000:visfz_mt2:5:320", "pepper_swap:3:6000:visfz_mt2:130"):
        with pytest.raises(ConfigError, match="TASK:SEEDS:SEED_START:POLICY_STAGE:LO:HI"):
            config_from_flags(["--takeovers", bad])


def test_detoured_demos_lie_in_their_own_directory_and_record_with_their_detours(tmp_path: Path) -> None:
    """Demos with perturbed places (``--demos TASK:N:SEED:PROB:LO:HI``) are other episodes than the plain ones of
    the same seeds: they lie in a directory of the store named by their detours, train in the order of their own
    names, are recorded with ``--place-detours``, and leave the metadata of a config without them as it was."""
    cfg = config_from_flags(["--data", str(tmp_path), "--demos", "pepper_swap:1:7002",
                             "pepper_swap:2:7000:0.5:0.02:0.06"])
    rule = Demos("pepper_swap", 2, 7000, (0.5, 0.02, 0.06))
    assert cfg.data.demos[1] == rule and Demos.parse(str(rule)) == rule
    sub = "detours_0.5_0.02_0.06"
    assert cfg.data.episode_names() == [f"{sub}/pepper_swap_7000", f"{sub}/pepper_swap_7001", "pepper_swap_7002"]
    assert [p.name for p in cfg.data.episode_dirs()] == ["pepper_swap_7000", "pepper_swap_7001", "pepper_swap_7002"]
    with pytest.raises(ConfigError, match="named both as plain and as detoured"):  # one name, two episodes
        config_from_flags(["--demos", "pepper_swap:1:7001", "pepper_swap:2:7000:0.5:0.02:0.06"])
    assert "2 pepper_swap demos (seeds 7000..7001) with 0.5 of their places detoured by 2-6 cm" in cfg.data.describe()
    cmd = rule.command(tmp_path, 224)
    assert cmd[cmd.index("--out") + 1] == str(tmp_path / sub)
    assert cmd[-2:] == ["--place-detours", "0.5:0.02:0.06"]
    (tmp_path / "pepper_swap_7002").mkdir()
    (tmp_path / "pepper_swap_7002" / "metadata.yaml").write_text("")  # the plain demo is there, the detoured not
    with pytest.raises(ConfigError, match="are not under .* record them with .*--place-detours 0.5:0.02:0.06"):
        cfg.with_(out=tmp_path / "run").check_paths()
    assert "detours" in json.dumps(cfg.to_dict()["data"]["demos"][1])
    assert "detours" not in json.dumps(config_from_flags(["--demos", "pepper_swap:1:7000"]).to_dict())
    for bad in ("pepper_swap:2:7000:0.5:0.06:0.02", "pepper_swap:2:7000:0.5:0.02"):
        with pytest.raises(ConfigError, match="PROB:LO:HI"):
            config_from_flags(["--demos", bad])


def test_grasp_detoured_demos_are_a_rule_of_their_own(tmp_path: Path) -> None:
    """``--demos TASK:N:SEED:grasp:PROB:LO:HI``: demos whose approaches are detoured lie in a directory of their
    own (not the place detours'), are recorded with ``--grasp-detours``, and say so in their description and
    metadata; a rule of place detours keeps its metadata as before."""
    cfg = config_from_flags(["--data", str(tmp_path), "--demos", "shelf_placement:2:7100:0.5:0.02:0.06",
                             "shelf_placement:2:7000:grasp:0.5:0.02:0.06"])
    place, grasp = cfg.data.demos
    assert cfg.data.episode_names()[0] == "detours_0.5_0.02_0.06/shelf_placement_7100"
    assert grasp == Demos("shelf_placement", 2, 7000, (0.5, 0.02, 0.06), "grasp") and place.detour_at == "place"
    assert Demos.parse(str(grasp)) == grasp and str(grasp) == "shelf_placement:2:7000:grasp:0.5:0.02:0.06"
    assert grasp.names() == ["grasp_detours_0.5_0.02_0.06/shelf_placement_7000",
                             "grasp_detours_0.5_0.02_0.06/shelf_placement_7001"]
    assert "with 0.5 of their approaches detoured by 2-6 cm" in grasp.describe()
    assert grasp.command(tmp_path, 56)[-2:] == ["--grasp-detours", "0.5:0.02:0.06"]
    rules = cfg.to_dict()["data"]["demos"]
    assert rules[1]["detour_at"] == "grasp" and "detour_at" not in rules[0]
    with pytest.raises(ConfigError, match="grasp:"):
        config_from_flags(["--demos", "shelf_placement:2:7000:reach:0.5:0.02:0.06"])
    with pytest.raises(ConfigError, match="detour_at 'reach'"):
        Demos("shelf_placement", 2, 7000, (0.5, 0.02, 0.06), "reach")


def test_layout_rules_of_other_tasks_are_other_files() -> None:
    """A layouts file is reused by any rule that names it: two rules of one count, seed and size but other tasks
    (or another camera size) must not share one, for layouts and reset plans alike."""
    names = {Layouts(tasks, 4000).file_name(56) for tasks in (recipes.TASKS, ("shelf_placement",),
                                                                  ("pepper_banana", "pepper_swap"))}
    assert len(names) == 3 and Layouts(recipes.TASKS, 4000).file_name(112) not in names
    assert Layouts(("shelf_placement",), 4000).file_name(56) == "layouts_shelf_placement_4000_s30000_56px.npz"
    plans = {PlanLayouts(tasks, 500).file_name(56, ("external",)) for tasks in (("shelf_placement",),
                                                                                 ("pepper_swap",))}
    assert len(plans) == 2


def test_the_registry_is_a_chain_of_stages_each_after_its_parents() -> None:
    names = list(recipes.STAGES)
    for k, s in enumerate(recipes.STAGES.values()):
        assert all(p in names[:k] for p in s.parents), s.name
    assert [s.name for s in recipes.needed("visobj")] == ["block_ar_ngm", "block_ar_ngm_default", "visobj"]
    bundle_chain = recipes.chain(recipes.BUNDLE)
    line = [s.name for s in bundle_chain]
    assert bundle_chain[line.index(recipes.SPECIALIST) - 1].average == ("visfz_pb", "visfz_pb2")
    assert line[line.index(recipes.SPECIALIST):] == [
        recipes.SPECIALIST, recipes.MULTITASK, recipes.MULTITASK2, recipes.RESETPLANS, "visfz_mt2_rv_vision",
        "visfz_mt2_rv", "visfz_mt2_rv_ao", "visfz_mt2_rv_sg", "visfz_mt2_rv_soup", "visfz_mt2_rv_soup_rp",
        "visfz_mt2_rv_mix", recipes.BUNDLE]
    text = recipes.history("firstwin")
    assert text.startswith("block_ar_ngm 2200 on 128 demos per task of pepper_banana, pepper_swap, shelf_placement "
                           "(seeds 100..227); block_ar_ngm_default 3000 on 256 demos per task")
    assert text.endswith("visobj 900 2100 from block_ar_ngm_default's fp16 export; firstwin 800 2400@1600")
    short = recipes.scaled(recipes.get_stage("selffeed"), 0.001, 1 / 128)
    assert short.schedule == "2 3 4" and short.config.data.demos == recipes.per_task(2)
    assert recipes.scaled(recipes.get_stage("vision"), 1.0, 1 / 128).config.data.layouts.count == 63
    with pytest.raises(ConfigError, match="unknown stage 'nope'"):
        recipes.get_stage("nope")
    with pytest.raises(ConfigError, match="must end past the one before"):
        Stage("x", TrainConfig(), segments("10 5"))


def tiny(name: str, schedule: str, data: DataSpec, **kw) -> Stage:
    sch = segments(schedule)[-1]
    cfg = TrainConfig(data=data, model=ModelSpec("tiny"), optim=Optimizer(batch_planner=6, batch_expert=6),
                      schedule=Schedule(steps=sch.steps, stop_at=sch.stop_at, val_every=10), threads=1, **kw)
    return Stage(name, cfg, segments(schedule))


def test_a_stage_runs_its_segments_from_its_parent_and_records_its_provenance(demo_root: Path, tmp_path: Path,
                                                                              monkeypatch) -> None:
    data = DataSpec(demos=(Demos("pick", 1, 0), Demos("swap", 1, 1)))  # two of the three synthetic episodes
    reg = {s.name: s for s in (
        tiny("a", "3", data),
        tiny("b", "2 4@3", data, init=InitSpec(parent="a", from_export=True, keep_stats=True)),
        tiny("b2", "2", data, init=InitSpec(parent="b"), seed=1),
        Stage("mean", average=("b", "b2")),
        tiny("c", "2", DataSpec(demos=(Demos("pick", 2, 1),)), init=InitSpec(parent="mean")),
    )}
    runs = tmp_path / "runs"
    trained = []
    real = loop.train
    monkeypatch.setattr(loop, "train", lambda cfg, prov=None: trained.append(cfg) or real(cfg, prov))
    for s in list(reg.values())[:4]:
        run_stage(s, runs, demo_root, f"wayvla-train {s.name}", reg)
    assert [(c.out.name, c.schedule.steps, c.schedule.stop_at, c.resume) for c in trained] == [
        ("a", 3, None, False), ("b", 2, None, False), ("b", 4, 3, True), ("b2", 2, None, False)]
    assert trained[1].init.checkpoint == export_dir(runs, "a") and read_config(export_dir(runs, "a"))["dtype"] == \
        "float16"
    assert trained[3].init.checkpoint == runs / "b"
    b = read_config(runs / "b")
    assert b["norm_stats"] == read_config(runs / "a")["norm_stats"]  # keep_stats
    meta = b["metadata"]
    assert (meta["stage"], meta["parent"], meta["schedule"], meta["segment"], meta["step"]) == ("b", "a", "2 4@3",
                                                                                             "4@3", 3)
    assert meta["command"] == "wayvla-train b" and meta["init_from"] == "the fp16 export of a"
    assert meta["episodes"] == ["pick_0000", "swap_0001"] and meta["train_config"]["schedule"]["stop_at"] == 3
    assert meta["trained_from"] == recipes.history("b", reg) == (
        f"a 3 on {data.describe()}; b 2 4@3 from a's fp16 export")
    mean = read_config(runs / "mean")["metadata"]
    assert mean["stage"] == "mean" and mean["average_of"] == ["b", "b2"] and len(mean["averaged_from"]) == 2
    assert all(is_done(s, runs) for s in list(reg.values())[:4])
    trained.clear()
    for s in list(reg.values())[:4]:  # done: nothing runs again
        run_stage(s, runs, demo_root, None, reg)
    assert trained == []
    with pytest.raises(ConfigError, match="1 of the 2 pick demos .* are not under"):  # pick_0001 was never recorded
        run_stage(reg["c"], runs, demo_root, None, reg)
    # overrides: --steps makes one segment, --init a checkpoint of one's own instead of the parent's
    over = resolve(reg["b"], overrides={"schedule.steps": 5, "init.checkpoint": runs / "a", "optim.lr": 1e-3})
    assert over.schedule == "5" and over.config.init.parent is None and over.config.optim.lr == 1e-3


def test_wayvla_train_stage_resolves_the_registry_and_refuses_what_is_not_there(tmp_path: Path, capsys) -> None:
    from wayvla_core import train as train_mod

    assert train_mod.main(["visobj", "--dry-run", "--runs", str(tmp_path), "--config", "tiny"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and lines[0].startswith("wayvla-train --config tiny --data data/demos --demos "
                                                   "pepper_banana:256:100")
    assert f"--init {tmp_path}/block_ar_ngm_default_fp16" in lines[0] and "--steps 2100" in lines[1]
    assert "--resume" in lines[1] and "--resume" not in lines[0]
    assert train_mod.main(["nope"]) == 2
    assert "unknown stage 'nope'" in capsys.readouterr().err
    assert train_mod.main(["visobj", "--runs", str(tmp_path), "--data", str(tmp_path)]) == 2
    assert "block_ar_ngm_default is not trained yet" in capsys.readouterr().err
    cfg = train_mod.parse_args(["--data", str(tmp_path), "--out", "o", "--object-weight", "1"])
    assert cfg.readouts == ReadOuts(object_weight=1) and cfg.trainable == Trainable()
    assert json.dumps(cfg.to_dict())  # plain JSON for the checkpoint's metadata


def test_a_stage_from_a_committed_bundle_takes_it_from_git_and_needs_no_chain(tmp_path: Path) -> None:
    import subprocess

    from wayvla_core.training.stages import BUNDLED, export_from_git

    committed = [s for s in recipes.STAGES.values() if s.config is not None and s.config.init.committed]
    assert committed and all(recipes.needed(s.name) == [s] for s in committed)  # the full recipe starts from git
    short = resolve(committed[0], 0.001, 0.01)  # a shortened recipe has no such bundle: it runs the chain
    assert short.parents == (committed[0].parent,) and short.config.init.committed is None
    root = Path(__file__).resolve().parents[3]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    def committed(name: str) -> bytes:
        return subprocess.run(["git", "-C", str(root), "show", f"{head}:{BUNDLED}/{name}"], capture_output=True,
                              check=True).stdout

    source = Path(json.loads(committed("config.json"))["metadata"]["exported_from"]).name
    want = committed("model.safetensors")
    dst = export_from_git(head, source, tmp_path / "export", log=lambda m: None)
    assert (dst / "model.safetensors").read_bytes() == want and read_config(dst)["dtype"] == "float16"
    with pytest.raises(ConfigError, match=f"was exported from {source}, not from the stage other"):
        export_from_git(head, "other", tmp_path / "wrong")
    assert not (tmp_path / "wrong").exists()  # nothing half-written
    with pytest.raises(ConfigError, match="committed names the git revision"):
        InitSpec(parent="p", committed="9bf2d34")  # without from_export
