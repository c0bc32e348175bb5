"""`wayvla-train`: joint training of the planner and the action expert (paper §4.4).

    wayvla-train STAGE [--data data/demos] [--runs runs/policy] [overrides]   # a stage of the recipe registry
    wayvla-train --config small --data DIR --out DIR [flags]                  # one run described by flags
    torchrun --nproc_per_node 2 -m wayvla_core.train ...                      # DDP (gloo on CPU, nccl on GPUs)

A STAGE (``wayvla_core.training.recipes``) names its parent and its data by rule; it trains into RUNS/STAGE,
skipping the segments it has reached and resuming an interrupted one. Flags given with a STAGE override its
config (``--steps N``: one segment of N steps). The config, its checks and the flags: ``wayvla_core.training``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from pathlib import Path

from wayvla_core.training import recipes
from wayvla_core.training.config import ConfigError, TrainConfig, add_flags, apply_fields, given_fields, to_flags

DEMOS = Path("data/demos")  # a stage's demos store when --data is not given


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wayvla-train", description=__doc__.split("\n")[0], epilog=stage_list(),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stage", nargs="?", default=None, metavar="STAGE", help="a stage of the recipe registry")
    ap.add_argument("--runs", type=Path, default=Path("runs/policy"), help="where stage runs live (RUNS/STAGE)")
    ap.add_argument("--scale-steps", type=float, default=1.0, help="scale a stage's steps (a shortened recipe)")
    ap.add_argument("--scale-demos", type=float, default=1.0, help="scale a stage's demo and layout counts")
    ap.add_argument("--dry-run", action="store_true", help="print each segment's flag-style command and exit")
    add_flags(ap)
    return ap


def stage_list() -> str:
    """The registry, one line per stage (its parent and schedule), for --help."""
    lines = [f"stages (the bundled default is {recipes.BUNDLE}):"]
    for s in recipes.STAGES.values():
        if s.average:
            start = f"mean of {', '.join(s.average)}"
        else:
            start = f"from {s.parent}" + ("'s fp16 export" if s.config.init.from_export else "") if s.parent else \
                "from scratch"
        lines.append(f"  {s.name:21} {s.schedule:15} {start}: {s.why}")
    return "\n".join(lines)


def parse(argv: list[str] | None = None):
    """(namespace, the stage resolved or None, the flag-style config or None); argparse errors exit (status 2)."""
    ap = parser()
    a = ap.parse_args(argv)
    given = given_fields(a)
    try:
        if a.stage is not None:
            from wayvla_core.training.stages import resolve

            stage = recipes.get_stage(a.stage)
            return a, resolve(stage, a.scale_steps, a.scale_demos, None if stage.average else given), None
        cfg = apply_fields(TrainConfig(), given)
        cfg.check_paths()
    except ConfigError as e:
        ap.error(str(e))
    return a, None, cfg


def parse_args(argv: list[str] | None = None) -> TrainConfig:
    """The flag-style command line as a checked TrainConfig (argparse errors exit with status 2)."""
    a, stage, cfg = parse(argv)
    if stage is not None:
        parser().error("parse_args reads flag-style command lines; a STAGE runs through main")
    return cfg


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        a, stage, cfg = parse(argv)
    except SystemExit as e:  # a bad command line or config (argparse printed why), or --help
        return e.code if isinstance(e.code, int) else 2
    command = shlex.join(["wayvla-train", *argv])
    out = cfg.out if cfg is not None else a.runs / stage.name
    try:
        if a.dry_run:
            return dry_run(stage, cfg, a)
        if stage is not None:
            from wayvla_core.training.stages import run_stage

            # the chain it descends from as those runs saw it (scaled as this one is), for its provenance
            registry = {n: recipes.scaled(s, a.scale_steps, a.scale_demos) for n, s in recipes.STAGES.items()}
            run_stage(stage, a.runs, DEMOS, command, registry | {stage.name: stage})
        else:
            from wayvla_core.training.loop import train

            train(cfg, {"command": command})
    except (FileNotFoundError, ValueError) as e:
        print(f"wayvla-train: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        again = "run it again" if stage is not None else "continue with --resume"
        print(f"wayvla-train: interrupted; {again} (last save in {out})", file=sys.stderr)
        return 130
    return 0


def dry_run(stage, cfg: TrainConfig | None, a: argparse.Namespace) -> int:
    if stage is None:
        print(shlex.join(["wayvla-train", *to_flags(cfg)]))
        return 0
    if stage.average:
        print(shlex.join(["wayvla-average", *(str(a.runs / n) for n in stage.average), "--out",
                          str(a.runs / stage.name)]))
        return 0
    from wayvla_core.training.stages import segment_config

    for k, seg in enumerate(stage.segments):  # each segment after the first resumes the one before
        cfg = segment_config(stage, seg, a.runs, DEMOS)
        cfg = replace(cfg.with_layout_files(), resume=cfg.resume or k > 0)
        print(shlex.join(["wayvla-train", *to_flags(cfg)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
