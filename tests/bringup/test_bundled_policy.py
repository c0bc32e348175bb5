"""The bundled default checkpoint loads, plans a valid plan on a simulated observation, and `make demo`'s
pieces run end to end in a shortened form (one short recorded episode, no success required); the recipe
registry reproduces the provenance the checkpoint (and the bundles before it in its chain, read from git)
recorded."""

from __future__ import annotations

import hashlib
import json
import re
import shlex
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from wayvla_core.checkpoint import read_config
from wayvla_core.control.validation import PlanLimits, validate_plan
from wayvla_core.policy import Executor, Planner
from wayvla_core.policy_spec import default_checkpoint
from wayvla_core.profiles import get_profile
from wayvla_core.training import recipes
from wayvla_core.training.config import DataSpec, Demos, TrainConfig, config_from_flags
from wayvla_core.training.data import held_out
from wayvla_core.training.stages import BUNDLED, segment_config
from wayvla_core.types import Observation
from wayvla_ros.plan_msgs import plan_to_msg
from wayvla_sim.sim import DualArmSim

ROOT = Path(__file__).resolve().parents[2]


def test_bundled_checkpoint_is_the_trained_block_ar_ngm_policy() -> None:
    ckpt = default_checkpoint()
    assert ckpt is not None and ckpt == ROOT / "wayvla_core" / "wayvla_core" / "checkpoints" / "default"
    cfg = read_config(ckpt)
    meta = cfg["metadata"]
    assert (meta["decoder"], meta["conditioning"], meta["config"]) == ("block_ar", "ngm", "small")
    assert meta["git_revision"]
    # trained by wayvla-train, or the mean of such runs (wayvla-average: each run's own command kept)
    runs = meta["averaged_from"] if meta["command"].startswith("wayvla-average ") else [meta]
    assert runs and all(r["command"].startswith("wayvla-train ") for r in runs)
    assert all((r["train_config"]["model"]["decoder"], r["train_config"]["model"]["conditioning"])
               == ("block_ar", "ngm") for r in runs)
    assert cfg["dtype"] == "float16"
    assert "/work/" not in json.dumps(meta)  # committed: no paths of the machine it was trained on
    assert (ckpt / "model.safetensors").stat().st_size < 12 * 2**20


# The runs of the bundle's chain whose commands a bundled checkpoint recorded: (the commit whose bundle it was,
# its command, its episodes and held-out episodes (count, sha1 of the names joined by spaces, first 12 digits)).
# The current bundle's own run is read from its config.json.
RECORDED = {
    "block_ar_ngm": ("fef712a", "wayvla-train --config small --data data/demos --out runs/policy/block_ar_ngm "
                     "--decoder block_ar --conditioning ngm --steps 2200 --batch-planner 16 --batch-expert 16 "
                     "--lr 1e-3 --seed 0 --save-every 25 --val-every 100 --val-batches 4 --threads 1",
                     (384, "72699586df38"), (38, "b58c77712a4c")),
    "block_ar_ngm_default": ("b9f6cde", "wayvla-train --config small --data data/demos256 --out "
                             "runs/policy/block_ar_ngm_default --init runs/policy/block_ar_ngm --decoder block_ar "
                             "--conditioning ngm --steps 3000 --batch-planner 16 --batch-expert 16 --lr 5e-4 --seed 0 "
                             "--save-every 25 --val-every 100 --val-batches 4", (768, "6cbdd69164d5"),
                             (77, "37eea4f5395d")),
    **{name: (commit, "wayvla-train --config small --data " + data + " --out runs/policy/" + name + " --init "
              "runs/policy/" + parent + " --init-stats --freeze-vision --decoder block_ar --conditioning ngm --steps "
              + steps + " --batch-planner 16 --batch-expert 16 --seed " + seed + " --lr 3e-4 --warmup 20 "
              "--state-noise-prob 0.5 --state-noise-bins 12 --first-window-frac 0.5 --self-feed-prob 1.0 "
              "--object-first-block --object-weight 3 --object-yaw-weight 1 --object-yaw-names banana --threads 2",
              eps, val)
       for name, commit, data, parent, steps, seed, eps, val in (
           ("visfz_sf1", "35b688f", "data/demos512", "visfz", "1500", "0", (1536, "f5e21cc8af44"),
            (154, "95b6883ddff6")),
           ("visfz_pb", "609f9c1", "data/demos_pb512_ps256", "visfz_sf2", "2000", "0", (768, "d416727c7f59"),
            (77, "0ef4a9ec5728")),
           ("visfz_pb2", "609f9c1", "data/demos_pb512_ps256", "visfz_pb", "1500", "1", (768, "d416727c7f59"),
            (77, "997b08666d7a")))},
}


def digest(names: list[str]) -> tuple[int, str]:
    return len(names), hashlib.sha1(" ".join(names).encode()).hexdigest()[:12]


def committed_metadata(rev: str) -> dict:
    """The metadata of the bundled default as committed at git revision ``rev``."""
    path = f"{rev}:{BUNDLED}/config.json"
    out = subprocess.run(["git", "-C", str(ROOT), "show", path], capture_output=True, text=True, check=True).stdout
    return json.loads(out)["metadata"]


def specialist_metadata() -> dict:
    """The metadata of the pepper_banana specialist, as committed at ``recipes.SPECIALIST_REV``."""
    return committed_metadata(recipes.SPECIALIST_REV)


def check_stage_run(meta: dict, name: str) -> None:
    """A `make policy` run's metadata is the registry stage's: its config (but paths), its chain, its data rules'
    episodes and its seed's held-out ones; it started from its parent's export as committed at the revision the
    stage names (itself, or the first stage back in its chain that starts from a committed export)."""
    stage = recipes.get_stage(name)
    assert meta["command"].startswith(f"wayvla-train {name} ") and meta["exported_by"] == "make policy"
    # the run's config as `make policy` (or `wayvla-train STAGE --runs runs/policy`) resolves it: paths relative
    ours = segment_config(stage, stage.segments[-1], Path("runs/policy"), Path("data/demos")).to_dict()
    assert {**meta["train_config"], "resume": None} == {**ours, "resume": None}  # resumed or not: the same run
    init = stage.config.init
    assert ours["init"]["checkpoint"] == f"runs/policy/{stage.parent}" + ("_fp16" if init.from_export else "")
    root = next(s for s in reversed(recipes.chain(name)) if s.config is not None and s.config.init.committed)
    parent = committed_metadata(root.config.init.committed)
    assert parent["command"].startswith(f"wayvla-train {root.parent} ") or root.parent == recipes.SPECIALIST
    assert Path(parent["exported_from"]).name == root.parent and root.config.init.from_export
    assert meta["step"] == stage.end and meta["trained_from"] == recipes.history(name)
    # in the order training reads them, by name (a detoured rule's directory left out, as the metadata writes them)
    names = [d.name for d in replace(stage.config.data, root=Path("data/demos")).episode_dirs()]
    assert meta["episodes"] == names
    assert meta["val_episodes"] == [names[k] for k in held_out(len(names), stage.config.seed)]


def test_the_bundle_is_its_registry_stage_run_as_recorded() -> None:
    check_stage_run(read_config(default_checkpoint())["metadata"], recipes.BUNDLE)


def test_the_bundles_before_it_are_their_registry_stages_run_as_recorded() -> None:
    """The multi-task bundles the current one starts from, as git holds them at RESETPLANS_REV, MULTITASK2_REV and
    MULTITASK_REV."""
    check_stage_run(committed_metadata(recipes.RESETPLANS_REV), recipes.RESETPLANS)
    check_stage_run(committed_metadata(recipes.MULTITASK2_REV), recipes.MULTITASK2)
    check_stage_run(committed_metadata(recipes.MULTITASK_REV), recipes.MULTITASK)


def same_training(recorded: TrainConfig, ours: TrainConfig) -> None:
    """Every field equal but where the data, the output and the init checkpoint are (paths of the run)."""
    def strip(c: TrainConfig) -> TrainConfig:
        init = replace(c.init, checkpoint=Path("INIT") if c.init.given else None, parent=None, from_export=False)
        return replace(c, data=DataSpec(), out=None, init=init)

    assert strip(recorded) == strip(ours)


def test_the_registry_reproduces_the_recorded_runs_of_the_bundles_chain() -> None:
    """Each recorded command, read back as a config, is the registry stage's (flags, steps, seed, init); the
    stage's data rules name exactly the recorded episodes, and its seed draws exactly the recorded held-out ones."""
    meta = specialist_metadata()
    runs = {name: (cmd, digest_eps, digest_val) for name, (_, cmd, digest_eps, digest_val) in RECORDED.items()}
    runs[recipes.SPECIALIST] = (meta["command"], digest(meta["episodes"]), digest(meta["val_episodes"]))
    for name, (command, eps, val) in runs.items():
        stage = recipes.get_stage(name)
        words = shlex.split(command)
        recorded = config_from_flags(words[1:])
        same_training(recorded, stage.segment_config(stage.segments[-1]))
        assert len(stage.segments) == 1 and stage.end == recorded.schedule.steps
        init = words[words.index("--init") + 1] if "--init" in words else None
        if name == recipes.SPECIALIST:  # trained from the bundle before it, the fp16 mean that stage re-creates
            assert init == "wayvla_core/wayvla_core/checkpoints/default" and "visfz_pb_avg fp16" in meta["init"]
            assert stage.parent == "visfz_pb_avg" and stage.config.init.from_export
        else:
            assert (Path(init).name if init else None) == stage.parent, name
        names = stage.config.data.episode_names()
        assert digest(names) == eps, name
        assert digest([names[k] for k in held_out(len(names), stage.config.seed)]) == val, name
    assert meta["data_seed"] == 2 and meta["step"] == recipes.get_stage(recipes.SPECIALIST).end == 1500
    assert meta["demo_seeds"].endswith("this run: pepper_banana 100..611")


def test_the_registry_reproduces_the_bundles_recorded_chain() -> None:
    """metadata.trained_from (written by the shell recipe the registry replaced) names the chain's stages, their
    schedules and their data: the registry's chain to the bundle is that one."""
    text = specialist_metadata()["trained_from"]
    m = re.fullmatch(r"block_ar_ngm after (\d+) steps on (\d+) demos per task, then (\d+) steps on (\d+), then "
                     r"the fine-tuning stages \(schedules\) (.*)", text)
    assert m, text
    per_task = lambda n: DataSpec(demos=recipes.per_task(int(n)))  # noqa: E731
    expected = [("block_ar_ngm", m[1], per_task(m[2]), False), ("block_ar_ngm_default", m[3], per_task(m[4]), False)]
    data, export = per_task(m[4]), False
    for item in m[5].split("; "):
        head = re.fullmatch(r"then (its fp16 export )?on (.*): (.*)", item)
        if head:
            export, words, item = bool(head[1]), head[2], head[3]
            if g := re.fullmatch(r"(\d+) demos per task and (\d+) layouts per task", words):
                data, layouts = per_task(g[1]), int(g[2])
            elif g := re.fullmatch(r"(\d+) pepper_banana and (\d+) pepper_swap demos", words):
                data = DataSpec(demos=(Demos("pepper_banana", int(g[1])), Demos("pepper_swap", int(g[2]))))
            elif g := re.fullmatch(r"the (\d+) pepper_banana demos alone", words):
                data = DataSpec(demos=(Demos("pepper_banana", int(g[1])),))
            else:
                raise AssertionError(f"unknown data in {item!r}")
        if mean := re.fullmatch(r"the mean of (\w+)'s and (\w+)'s weights", item):
            expected.append(("mean", f"{mean[1]} {mean[2]}", None, False))
            continue
        name, schedule = item.split(" ", 1)
        expected.append((name, schedule, data, export))
        export = False
    chain = recipes.chain(recipes.SPECIALIST)
    ours = [("mean", " ".join(s.average), None, False) if s.average else
            (s.name, s.schedule, replace(s.config.data, layouts=None), s.config.init.from_export
             and s.name != "visobj") for s in chain]  # visobj's start from the default's export goes unsaid there
    assert ours == expected
    vision = recipes.get_stage("vision").config.data.layouts
    assert vision.count == layouts and vision.tasks == recipes.TASKS
    assert [s.name for s in chain if s.config is not None and s.config.data.layouts] == ["vision"]
    assert recipes.get_stage("visobj").config.init.from_export  # as the shell recipe before the registry started it


def test_bundled_policy_plans_a_valid_plan_and_actions_within_limits() -> None:
    ckpt = default_checkpoint()
    planner = Planner.from_checkpoint(ckpt)
    executor = Executor.sharing(planner)
    prof = get_profile("dual_arm")
    sim = DualArmSim(image_size=224, cameras=("external", "left_wrist"))
    instruction = sim.reset("pepper_banana", sim.task.eval_seeds[0])
    state = sim.joint_positions()
    obs = Observation(images={c: sim.render(c) for c in ("external", "left_wrist")}, state=state,
                      instruction=instruction)
    plan = planner.plan(obs, instruction, decoder="block_ar")
    assert plan.backbone_passes <= 8 and 1 <= len(plan.waypoints) <= 7
    lim = prof.limits()
    msg = plan_to_msg(plan, 1, prof.config_names, prof.gripper_names, stamp_s=0.0)
    checked = validate_plan(msg, PlanLimits(prof.config_names, prof.gripper_names,
                                            lim.position_lo[:14], lim.position_hi[:14]))
    assert len(checked.waypoints) == len(plan.waypoints)
    actions = executor.actions(obs, instruction, state, plan.waypoints[0])
    assert actions.shape == (32, 16) and np.isfinite(actions).all()
    sim.close()


@pytest.mark.integration
def test_demo_runs_a_short_recorded_episode_and_reports(tmp_path: Path) -> None:
    out = subprocess.run([str(ROOT / "bringup_scripts" / "demo.sh"), "--timeout", "12"], capture_output=True,
                         text=True, timeout=240, stdin=subprocess.DEVNULL, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    text = out.stdout
    assert "policy wayvla_core/wayvla_core/checkpoints/default" in text
    assert "Plan ms" in text and "Duty %" in text and "block_ar" in text
    bag = ROOT / text.split("demo: bag ")[1].split(",")[0]
    assert (bag / "metadata.yaml").is_file() and (bag / "timeline.png").stat().st_size > 10_000
    assert "success=" in text


def test_demo_refuses_an_unknown_task_before_starting_anything() -> None:
    out = subprocess.run([str(ROOT / "bringup_scripts" / "demo.sh"), "--task", "pepper_salad"], capture_output=True,
                         text=True, timeout=60, stdin=subprocess.DEVNULL, cwd=ROOT)
    assert out.returncode == 2 and "demo: unknown --task pepper_salad" in out.stderr
    assert "sim_stack" not in out.stdout


@pytest.mark.integration
@pytest.mark.parametrize("flag,value,log", [("--executor-param", "expert_compile:=fast", "executor"),
                                            ("--sim-param", "image_size:=5", "sim_bridge")])
def test_demo_with_a_node_that_cannot_start_fails_at_once_naming_it(flag: str, value: str, log: str) -> None:
    """A node that exits at start (a bad parameter) stops the stack; the demo says so at once instead of waiting
    out its startup limits (60 s for the sim's services, 900 s for the executor: a first compile on a loaded
    machine)."""
    t0 = time.monotonic()
    out = subprocess.run([str(ROOT / "bringup_scripts" / "demo.sh"), flag, value], capture_output=True, text=True,
                         timeout=200, stdin=subprocess.DEVNULL, cwd=ROOT)
    assert out.returncode == 1, out.stdout[-2000:] + out.stderr[-2000:]
    # the stack may stop before or after the sim bridge's services are up
    assert re.search(r"stopped before the (sim|executor) was up: a node failed to start", out.stderr), out.stderr
    assert time.monotonic() - t0 < 45
    run_dir = ROOT / out.stdout.split(" run in ")[1].split()[0]
    assert value.split(":=")[0] in (run_dir / f"{log}.log").read_text()
