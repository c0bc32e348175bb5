#!/usr/bin/env python3
"""`make policy`: the recipe registry (wayvla_core.training.recipes) run in order, then the bundled default.

    python bringup_scripts/make_policy.py                       # the bundle's stages, then its export (~1 h)
    python bringup_scripts/make_policy.py --all                 # every stage of the registry (many hours)
    python bringup_scripts/make_policy.py --until block_ar_ngm  # one stage and what it needs, exported
    python bringup_scripts/make_policy.py --all --scale-steps 0.001 --scale-demos 0.005 --config tiny  # the tests'

Each stage's demos (and labelled layouts) are recorded by rule into one store (--data) where missing; stages whose
parents are done run side by side (--parallel), each as `wayvla-train STAGE` with its log in RUNS/STAGE.log;
finished stages are skipped, an interrupted one resumes. Flags this script does not know are wayvla-train
overrides passed to every training stage. The last stage is exported as fp16 with repository-relative metadata.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from wayvla_core.training import recipes
from wayvla_core.training.config import ConfigError, Takeovers, add_flags, given_fields
from wayvla_core.training.model import model_config
from wayvla_core.training.stages import export_fp16, is_done, parent_export, progress, resolve, run_dir

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_EXPORT = ROOT / "wayvla_core" / "wayvla_core" / "checkpoints" / "default"


def say(msg: str) -> None:
    tqdm.write(f"make policy: {msg}")
    sys.stdout.flush()


def tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def run_side_by_side(jobs: list[tuple[str, list[str], Path]], parallel: int, on_poll=None) -> list[str]:
    """Run (name, command, log) jobs, ``parallel`` at a time; the names of those that failed."""
    failed, queue, running = [], list(jobs), []
    while queue or running:
        while queue and len(running) < max(1, parallel):
            name, cmd, log = queue.pop(0)
            log.parent.mkdir(parents=True, exist_ok=True)
            f = open(log, "a")  # noqa: SIM115 (closed when the process ends)
            f.write(f"\n== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
            f.flush()
            running.append((name, subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL),
                            f, log))
        time.sleep(0.5)
        if on_poll:
            on_poll()
        for job in list(running):
            name, proc, f, log = job
            if proc.poll() is None:
                continue
            f.close()
            running.remove(job)
            if proc.returncode != 0:
                failed.append(name)
                print(f"make policy: {name} failed (log {log}):\n{tail(log)}", file=sys.stderr, flush=True)
    return failed


def run_here(name: str, cmd: list[str], log: Path, on_poll) -> list[str]:
    """One job in this process (``cmd`` is ``python -m wayvla_core.train ARGS``: its main), output to ``log``;
    [name] if it failed. Saves the interpreter start and the imports of a process per stage."""
    import contextlib
    import threading
    import traceback

    import torch

    from wayvla_core import train as train_cli

    done, threads = threading.Event(), torch.get_num_threads()  # a stage's --threads holds for that stage only

    def poll() -> None:
        while not done.wait(2.0):
            on_poll()

    threading.Thread(target=poll, daemon=True).start()
    with open(log, "a") as f:
        f.write(f"\n== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
        f.flush()
        with contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
            try:
                rc = train_cli.main(cmd[3:])
            except Exception:  # noqa: BLE001 (reported with the log's tail, as a process's failure would be)
                traceback.print_exc()
                rc = 1
    done.set()
    torch.set_num_threads(threads)
    if rc != 0:
        print(f"make policy: {name} failed (log {log}):\n{tail(log)}", file=sys.stderr, flush=True)
        return [name]
    return []


def recording_jobs(stage: recipes.Stage, store: Path, runs: Path, parallel: int) -> list[tuple[str, list[str], Path]]:
    """The recordings of the stage's missing demos, each rule's split into seed ranges of at most an even share of
    all that is missing, so that ``parallel`` recorders stay busy to the end (one rule may hold most of them)."""
    d = stage.config.data
    present = lambda name: (store / name / "metadata.yaml").is_file()  # noqa: E731
    missing = {rule: [s for s, n in zip(rule.seeds, rule.names(), strict=True) if not present(n)] for rule in d.demos}
    share = max(1, -(-sum(map(len, missing.values())) // max(1, parallel)))  # ceil(missing / parallel)
    jobs = []
    for rule, seeds in missing.items():
        if seeds:
            say(f"recording {len(seeds)} of the {rule.describe()} for {stage.name}")
        for part in (seeds[i:i + share] for i in range(0, len(seeds), share)):
            # the seed range from the part's first to its last missing seed; the recorder skips those present
            chunk = replace(rule, episodes=part[-1] - part[0] + 1, seed_start=part[0])
            jobs.append((len(part), f"recording {rule.task} {part[0]}..{part[-1]}",
                         chunk.command(store, d.image_size), runs / f"record_{rule.task}_{part[0]}.log"))
    return [job for _, *job in sorted(jobs, key=lambda j: -j[0])]  # the largest first: they end together


def record_takeovers(stage: recipes.Stage, rule: Takeovers, store: Path, runs: Path, parallel: int) -> None:
    """Record a takeover rule of the stage (its seeds split over ``parallel`` recorders) into the rule's directory,
    complete with its ``DONE`` file; a directory left by an interrupted recording is recorded again."""
    out = store / rule.dir_name()
    if (out / rule.DONE).is_file():
        return
    init = stage.config.init
    if rule.policy != init.parent or not init.from_export:
        raise ConfigError(f"stage {stage.name}: {rule.describe()}: the takeovers' policy must be the fp16 export "
                          f"the stage starts from ({init.parent})")
    export = parent_export(stage, runs, say)
    shutil.rmtree(out, ignore_errors=True)
    share, end = -(-rule.seeds // max(1, parallel)), rule.seed_start + rule.seeds
    jobs = [(f"takeovers {rule.task} {s}..{min(s + share, end) - 1}",
             rule.command(out, export, stage.config.data.image_size, s, min(share, end - s)),
             runs / f"takeovers_{rule.task}_{s}.log") for s in range(rule.seed_start, end, share)]
    say(f"recording {rule.describe()} for {stage.name}")
    if run_side_by_side(jobs, parallel):
        raise SystemExit(1)
    kept = sum((e / "metadata.yaml").is_file() for e in out.iterdir())
    (out / rule.DONE).write_text(json.dumps({"rule": str(rule), "kept": kept, "policy_export": str(export)}))
    say(f"{kept} takeover demos of {rule.seeds} seeds kept in {out}")


def ensure_data(stage: recipes.Stage, store: Path, runs: Path, parallel: int) -> None:
    """Record the stage's missing demos (``recording_jobs``, ``parallel`` processes at a time) and takeovers,
    annotate the demos for the read-outs, write its layouts and reset-plans files."""
    cfg = stage.config
    d = cfg.data
    if run_side_by_side(recording_jobs(stage, store, runs, parallel), parallel):
        raise SystemExit(1)
    for rule in d.takeovers:
        record_takeovers(stage, rule, store, runs, parallel)
    def unlabelled(name: str) -> bool:
        f = store / name / "objects.json"
        # the arms' order needs each file's arm_objects (demos recorded before they existed lack them)
        return not f.is_file() or (cfg.readouts.object_order == "arm" and "arm_objects" not in json.loads(
            f.read_text()))

    if cfg.readouts.any:  # each directory of episodes (a detoured rule's is its own) that has one to annotate
        for folder in sorted({(store / n).parent for n in d.episode_names() if unlabelled(n)}):
            subprocess.run(["wayvla-sim-demos", "--annotate", "--out", str(folder)], check=True)
    if d.layouts is not None:
        size = model_config(cfg).image_size
        f = store / d.layouts.file_name(size)
        if not f.is_file():
            say(f"writing {d.layouts.describe()} at {size} px for {stage.name}")
            subprocess.run(d.layouts.command(f, d.image_size, size), check=True, stdout=subprocess.DEVNULL)
    mcfg = model_config(cfg)
    for rule in d.plans:  # rendered for the model's cameras and size, as its demos' frames reach it
        f = store / rule.file_name(mcfg.image_size, tuple(mcfg.cameras))
        if not f.is_file():
            say(f"writing {rule.describe()} at {mcfg.image_size} px for {stage.name}")
            subprocess.run(rule.command(f, d.image_size, mcfg.image_size, tuple(mcfg.cameras), parallel),
                           check=True, stdout=subprocess.DEVNULL)


def parse(argv: list[str] | None):
    ap = argparse.ArgumentParser(prog="make policy", description=__doc__.split("\n")[0], allow_abbrev=False,
                                 epilog="Any other flag is a wayvla-train override for every training stage "
                                        "(wayvla-train --help lists them and the stages).")
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "demos", help="the demos store the rules pick from")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "policy", help="where the stages' runs go")
    ap.add_argument("--export-to", type=Path, default=DEFAULT_EXPORT,
                    help="where the last stage is exported (fp16)")
    ap.add_argument("--until", metavar="STAGE", default=None, help="run STAGE and what it needs, and export it")
    ap.add_argument("--all", action="store_true", help="run every stage of the registry (the ablation variants and "
                    "the bundle's whole chain too), then export the bundle")
    ap.add_argument("--no-export", action="store_true", help="leave the bundled checkpoint as it is")
    ap.add_argument("--parallel", type=int, default=3, help="stages and recordings side by side (1: in turn)")
    ap.add_argument("--scale-steps", type=float, default=1.0, help="scale every stage's steps (a shortened run)")
    ap.add_argument("--scale-demos", type=float, default=1.0, help="scale every demo and layout count")
    a, rest = ap.parse_known_args(argv)
    if any(w.split("=")[0] in ("--data", "--out", "--runs") for w in rest):
        ap.error("the stages' --data / --out are this script's --data / --runs")
    over = argparse.ArgumentParser(prog="make policy (wayvla-train overrides)")
    add_flags(over)
    return ap, a, rest, given_fields(over.parse_args(rest))


def main(argv: list[str] | None = None) -> int:
    try:
        return make_policy(argv)
    except KeyboardInterrupt:
        print("make policy: interrupted; run it again to resume (finished stages are kept)", file=sys.stderr)
        return 130


def make_policy(argv: list[str] | None = None) -> int:
    ap, a, rest, overrides = parse(argv)
    target = a.until or recipes.BUNDLE
    try:
        # every stage as its run sees it (scaled, overridden): their provenance and progress come from these
        reg = {n: resolve(s, a.scale_steps, a.scale_demos, None if s.average else overrides)
               for n, s in recipes.STAGES.items()}
        names = [s.name for s in (reg.values() if a.all else recipes.needed(target, reg))]
    except ConfigError as e:
        ap.error(str(e))
    todo = [reg[n] for n in names]
    runs, store = a.runs.resolve(), a.data.resolve()
    runs.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    train_stages = [s for s in todo if not s.average]
    bar = tqdm(total=sum(s.end for s in train_stages), initial=sum(progress(s, runs) for s in train_stages),
               unit="step", desc="make policy", dynamic_ncols=True)

    def poll() -> None:
        bar.n = sum(progress(s, runs) for s in train_stages)
        bar.refresh()

    while True:
        for s in [s for s in todo if is_done(s, runs)]:
            say(f"{s.name} is done ({'the mean' if s.average else f'step {s.end}'}; {run_dir(runs, s.name)})")
            todo.remove(s)
        if not todo:
            break
        ready = [s for s in todo if all(is_done(reg[p], runs) for p in s.parents)]
        if not ready:
            print(f"make policy: no stage can start ({', '.join(s.name for s in todo)} wait for stages that did not "
                  "finish)", file=sys.stderr)
            return 1
        jobs = []
        for s in ready[:max(1, a.parallel)]:
            if not s.average:
                try:
                    ensure_data(s, store, runs, a.parallel)
                except ConfigError as e:
                    print(f"make policy: {e}", file=sys.stderr)
                    return 1
            cmd = [sys.executable, "-m", "wayvla_core.train", s.name, "--runs", str(runs), "--data", str(store)]
            if not s.average:
                cmd += ["--scale-steps", str(a.scale_steps), "--scale-demos", str(a.scale_demos), *rest]
            what = f"averaging {', '.join(s.average)}" if s.average else f"training {s.name} ({s.schedule})"
            say(f"{what}; log {run_dir(runs, s.name)}.log")
            jobs.append((s.name, cmd, runs / f"{s.name}.log"))
        failed = run_side_by_side(jobs, a.parallel, poll) if len(jobs) > 1 else run_here(*jobs[0], poll)
        poll()
        if failed:
            print(f"make policy: {', '.join(failed)} failed (logs in {runs})", file=sys.stderr)
            return 1
    bar.close()
    if not a.no_export:
        export(reg[target], runs, a.export_to, reg)
    say(f"done in {(time.time() - t0) / 60:.0f} min")
    return 0


def export(stage: recipes.Stage, runs: Path, dst: Path, registry: dict) -> None:
    """The stage's run as the bundled default: fp16, its provenance from the stage objects, paths relative to the
    repository."""
    src = run_dir(runs, stage.name)
    extra = {"exported_by": "make policy", **recipes.provenance(stage, registry)}
    if stage.config is not None:
        extra["demo_seeds"] = recipes.demo_seeds(stage)
    for k in ("stage", "parent", "schedule"):  # the run's own, as its checkpoint recorded them
        extra.pop(k, None)
    export_fp16(src, dst, extra, root=ROOT)
    meta = json.loads((dst / "config.json").read_text())["metadata"]
    what = "bundled default checkpoint" if dst.resolve() == DEFAULT_EXPORT.resolve() else "checkpoint"
    say(f"{what} written to {dst} (fp16, from {src}, step {meta.get('step')})")


if __name__ == "__main__":
    sys.exit(main())
