"""Running a recipe stage: its run directory ``RUNS/<stage>``, its parent's checkpoint (or that checkpoint's fp16
export, written on first use), its segments one after another, each skipped once reached and resumed from its
saved state when interrupted; an average stage writes the mean of its inputs. Every checkpoint records the stage's
provenance (``recipes.provenance``) beside the command that ran it."""

from __future__ import annotations

import json
import os
import subprocess
import time
from dataclasses import replace
from pathlib import Path

from wayvla_core.training import recipes
from wayvla_core.training.config import TRAIN_STATE, ConfigError, TrainConfig, apply_fields
from wayvla_core.training.loop import reached_step
from wayvla_core.training.recipes import Segment, Stage


def run_dir(runs: Path, name: str) -> Path:
    return Path(runs) / name


def export_dir(runs: Path, name: str) -> Path:
    """Where the fp16 export of stage ``name``'s run goes (what a ``from_export`` child starts from)."""
    return Path(runs) / f"{name}_fp16"


def is_done(stage: Stage, runs: Path) -> bool:
    out = run_dir(runs, stage.name)
    if stage.average:
        return (out / "config.json").is_file()
    return reached_step(out) >= stage.end


def progress(stage: Stage, runs: Path) -> int:
    """Steps of the stage done (an average counts as none)."""
    return 0 if stage.average else min(stage.end, reached_step(run_dir(runs, stage.name)))


def resolve(stage: Stage, scale_steps: float = 1.0, scale_demos: float = 1.0, overrides: dict | None = None
            ) -> Stage:
    """The stage as a run will see it: scaled (``recipes.scaled``), then the given fields (``{"optim.lr": 1e-3}``)
    set on every segment; ``schedule.steps`` (and ``schedule.stop_at``) replace the segments by one."""
    if stage.config is not None and stage.config.init.committed and (
            (scale_steps, scale_demos) != (1.0, 1.0) or any(k.startswith("model.") for k in overrides or {})):
        # the committed bundle is the full recipe's: a shortened or reconfigured recipe runs the parent's chain
        stage = replace(stage, config=replace(stage.config, init=replace(stage.config.init, committed=None)))
    stage = recipes.scaled(stage, scale_steps, scale_demos)
    over = dict(overrides or {})
    if stage.average:
        if over:
            raise ConfigError(f"stage {stage.name} averages {', '.join(stage.average)}: nothing to override")
        return stage
    segs = stage.segments
    steps, stop = over.pop("schedule.steps", None), over.pop("schedule.stop_at", None)
    if steps is not None:
        segs = (Segment(steps, stop),)
    elif stop is not None:
        segs = (*segs[:-1], Segment(segs[-1].steps, stop))
    if "init.checkpoint" in over:  # a checkpoint of one's own instead of the parent's
        over |= {"init.parent": None, "init.from_export": False}
    cfg = apply_fields(stage.config, over).with_(**{"schedule.steps": segs[-1].steps,
                                                     "schedule.stop_at": segs[-1].stop_at})
    return replace(stage, config=cfg, segments=segs)


def segment_config(stage: Stage, seg: Segment, runs: Path, data_root: Path | None) -> TrainConfig:
    """The complete config of one segment: data under ``data_root``, out in ``runs``, the parent resolved, resumed
    where a saved state is."""
    cfg = stage.segment_config(seg)
    out = Path(cfg.out) if cfg.out is not None else run_dir(runs, stage.name)
    init = cfg.init
    if init.parent is not None and init.checkpoint is None:
        ck = (export_dir if init.from_export else run_dir)(runs, init.parent)
        init = replace(init, checkpoint=ck)
    data = cfg.data if cfg.data.root is not None or data_root is None else replace(cfg.data, root=Path(data_root))
    return replace(cfg, out=out, init=init, data=data, resume=(out / TRAIN_STATE).is_file())


def export_fp16(src: Path, dst: Path, extra: dict | None = None, root: Path | None = None) -> Path:
    """``src``'s checkpoint saved as fp16 at ``dst``, its metadata kept (plus ``exported_from`` and ``extra``);
    with ``root``, the paths in the metadata written relative to it (a committed checkpoint names no machine)."""
    from wayvla_core.checkpoint import load_checkpoint, save_checkpoint

    model = load_checkpoint(src)
    meta = dict(model.checkpoint_metadata, exported_from=str(src), **(extra or {}))
    if root is not None:
        meta = json.loads(json.dumps(meta).replace(str(Path(root).resolve()) + "/", ""))
    return save_checkpoint(dst, model, fp16=True, metadata=meta)


BUNDLED = "wayvla_core/wayvla_core/checkpoints/default"  # the bundled default, relative to the repository


def export_from_git(rev: str, parent: str, dst: Path, log=print) -> Path:
    """Write the bundled default as committed at git revision ``rev`` to ``dst``, where it is not there yet; it must
    be ``parent``'s export (its metadata says which run it was exported from)."""
    dst = Path(dst)
    if (dst / "config.json").is_file():
        return dst
    repo = Path(__file__).resolve().parents[3]
    files = {}
    for name in ("model.safetensors", "config.json"):
        r = subprocess.run(["git", "-C", str(repo), "show", f"{rev}:{BUNDLED}/{name}"], capture_output=True)
        if r.returncode != 0:
            raise ConfigError(f"the bundled default of git revision {rev} is not readable from {repo} "
                              f"({r.stderr.decode().strip()}): run from a git clone of wayvla with its history, or "
                              f"put {parent}'s fp16 export in {dst}")
        files[name] = r.stdout
    meta = json.loads(files["config.json"]).get("metadata", {})
    source = Path(str(meta.get("exported_from", ""))).name
    if source != parent:
        raise ConfigError(f"the bundled default of git revision {rev} was exported from {source or 'an unnamed run'}, "
                          f"not from the stage {parent}: fix init.committed in the recipe")
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "model.safetensors").write_bytes(files["model.safetensors"])
    (dst / "config.json").write_bytes(files["config.json"])  # last: a complete export has its config.json
    log(f"wayvla-train: {parent}'s fp16 export taken from the bundled default of git revision {rev} ({dst})")
    return dst


def parent_export(stage: Stage, runs: Path, log=print) -> Path:
    """The fp16 export of the parent a stage starts from (``init.from_export``), written where it is not there yet:
    from git where the parent is a committed bundle (``init.committed``), else from the parent's run."""
    init = stage.config.init
    src, dst = run_dir(runs, init.parent), export_dir(runs, init.parent)
    if init.committed:
        return export_from_git(init.committed, init.parent, dst, log)
    if not (dst / "config.json").is_file():
        if not (src / "config.json").is_file():
            raise ConfigError(f"stage {stage.name} starts from {init.parent}'s export: {src} is not trained yet")
        export_fp16(src, dst, {"exported_by": f"wayvla-train {stage.name}"})
        log(f"wayvla-train: {init.parent}'s fp16 export written to {dst}")
    return dst


def run_stage(stage: Stage, runs: Path, data_root: Path | None, command: str | None = None,
              registry: dict[str, Stage] | None = None, log=print) -> Path:
    """Train (or average) ``stage`` (already ``resolve``d) into ``RUNS/<stage>``; what is done is skipped."""
    from wayvla_core.training.loop import train

    runs = Path(runs)
    rank = int(os.environ.get("RANK", "0"))  # under torchrun: rank 0 writes what every rank then reads
    prov = recipes.provenance(stage, registry)
    if command:
        prov["command"] = command
    out = run_dir(runs, stage.name)
    if stage.average:
        if is_done(stage, runs):
            log(f"wayvla-train: {stage.name} is done ({out})")
            return out
        from wayvla_core.average import average_checkpoints

        if rank != 0:
            return out
        srcs = [run_dir(runs, n) for n in stage.average]
        missing = [str(s) for s in srcs if not (s / "config.json").is_file()]
        if missing:
            raise ConfigError(f"stage {stage.name} averages {', '.join(stage.average)}: {', '.join(missing)} not "
                              "trained yet")
        average_checkpoints(srcs, out, metadata=prov)
        log(f"wayvla-train: {stage.name}: the mean of {', '.join(stage.average)} written to {out}")
        return out
    init = stage.config.init
    if init.from_export and init.checkpoint is None:  # the parent's fp16 export, written once
        dst = parent_export(stage, runs, log) if rank == 0 else export_dir(runs, init.parent)
        for _ in range(600):  # the other ranks wait for rank 0's export (config.json is written last)
            try:
                json.loads((dst / "config.json").read_text())
                break
            except (OSError, ValueError):
                time.sleep(0.5)
    for k, seg in enumerate(stage.segments):
        cfg = segment_config(stage, seg, runs, data_root)
        at = reached_step(cfg.out)
        if at >= seg.end:
            log(f"wayvla-train: {stage.name} is at step {at}, past segment {k + 1} ({seg})")
            continue
        log(f"wayvla-train: {stage.name}, segment {k + 1} of {len(stage.segments)}: a schedule of {seg.steps} "
            f"steps, to step {seg.end}" + (f", resumed at step {at}" if cfg.resume else ""))
        train(cfg, {**prov, "segment": str(seg)})
    return out
