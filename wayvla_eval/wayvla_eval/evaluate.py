"""Closed-loop evaluation in simulation: ``wayvla-eval --checkpoint C --task T --seeds 50``.

Path used: the policy objects in-process (``wayvla_core.policy.Planner`` / ``Executor``) and the executor node's own
segment state machine, ruckig smoother and plan validation (``wayvla_core.control``), driven
synchronously in simulated time by a thin driver (``EpisodeRunner``) instead of ROS topics and timers: every
30 Hz tick the measured joint state goes into the controller, its command into the sim, and the sim steps one
control period. The planner and the expert run while the sim is paused, so their latency costs no sim time (the
node-based path, with real latency, is the bringup stack). As the paper does in simulation, a new plan is decoded
once the current plan has been executed (``--replan plan``); ``--replan receding`` executes only each plan's first
segment (the robot protocol). Each segment starts from the measured state; its first d_i actions are streamed one
per tick. ``--erase-endpoint`` sets q̃_i := s_i for every segment (for U).

Ablations that tell which half of the policy fails: ``--planner scripted`` replaces the planner by the oracle
plan (the waypoints extracted, as for training, from the scripted expert's trajectory for the episode's seed,
served M at a time from the first waypoint not yet executed); ``--executor interpolate`` replaces the expert
by linear interpolation from s_i to q_i over d_i steps with the waypoint's gripper (what a waypoint means
without the expert's refinement).
Both together execute the oracle plan by interpolation (a check of the waypoints and of the controller).

Each episode also records which of the task's sub-goals it reached (``<obj> grasped``, ``<obj> at target``,
``<obj> released``) and how close a TCP came to each object, so an unsuccessful policy shows where it stops.

Failure kinds of an unsuccessful episode, first that applies: sim_error (physics diverged or raised),
policy_error (the planner raised), nan_action (the expert gave non-finite actions at least once), invalid_plan
(a plan failed validation at least once), timeout (the step budget ran out).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from wayvla_core.metrics import success_summary, utility
from wayvla_core.policy_spec import PolicyInfo, PolicySpecError, load_policy
from wayvla_core.types import PLANNER_COMPILE_MODES, VALUE_BINS
from wayvla_sim.rollout import EXECUTORS, PATH, PLANNERS, REPLAN, EpisodeRunner, RolloutConfig

# --- many episodes, across processes -------------------------------------------------------------------------
_WORKER: EpisodeRunner | None = None


def _exit_with_parent(parent: int, poll_s: float = 0.5) -> None:
    """A worker whose evaluation was killed (SIGTERM/SIGKILL to it alone) ends too, instead of running on."""
    while os.getppid() == parent:
        time.sleep(poll_s)
    os._exit(1)


def _init_worker(spec: str, decoder: str | None, cfg: RolloutConfig, threads: int, parent: int | None = None) -> None:
    """``parent``: the evaluation's pid, passed from it rather than read here: a spawned worker imports for
    seconds before this runs, and an evaluation killed meanwhile would leave it reparented, watching the wrong pid."""
    global _WORKER
    import torch

    if parent is not None:
        threading.Thread(target=_exit_with_parent, args=(parent,), name="parent-watch", daemon=True).start()
    torch.set_num_threads(threads)
    planner, executor, _ = load_policy(spec, decoder)
    if cfg.denoise_steps is not None:
        executor.steps = cfg.denoise_steps
    planner.temperature = cfg.temperature
    planner.value_bins = cfg.value_bins
    executor.waypoint_pull = cfg.waypoint_pull
    executor.samples = cfg.expert_samples
    if cfg.compile != "eager":  # a model's policies: exported on their first calls, checked against eager there
        for policy in (planner, executor):
            if hasattr(policy, "compile"):
                policy.compile(cfg.compile)
    _WORKER = EpisodeRunner(planner, executor, cfg)


def _run_one(task: str, seed: int) -> dict:
    return _WORKER.run(task, seed)


def episode_list(tasks: list[str], n_seeds: int, seed_start: int | None = None) -> list[tuple[str, int]]:
    """The first ``n_seeds`` of each task's fixed evaluation seeds, or, with ``seed_start``, the seeds
    ``seed_start ..`` instead (tuning seeds: inference settings chosen on them do not fit the benchmark)."""
    from wayvla_sim.tasks import TASKS, make_task

    out = []
    for t in tasks:
        if t not in TASKS:
            raise SystemExit(f"unknown task {t!r}; known tasks: {', '.join(TASKS)} (or 'all')")
        seeds = make_task(t).eval_seeds
        if seed_start is None:
            if not 1 <= n_seeds <= len(seeds):
                raise SystemExit(f"--seeds must be in 1..{len(seeds)} (task {t} has {len(seeds)} fixed "
                                 "evaluation seeds)")
            out += [(t, s) for s in seeds[:n_seeds]]
            continue
        tuning = range(seed_start, seed_start + n_seeds)
        if seed_start < 0 or n_seeds < 1 or set(tuning) & set(seeds):
            raise SystemExit(f"--seed-start {seed_start} --seeds {n_seeds}: tuning seeds must be >= 0 and miss "
                             f"{t}'s evaluation seeds {seeds[0]}..{seeds[-1]}")
        out += [(t, s) for s in tuning]
    return out


def evaluate(spec: str, episodes: list[tuple[str, int]], cfg: RolloutConfig, workers: int = 1,
             decoder: str | None = None, progress: bool = True, desc: str = "episodes") -> list[dict]:
    """Per-episode result dicts, in the order of ``episodes``."""
    from tqdm import tqdm

    results: dict[int, dict] = {}
    bar = tqdm(total=len(episodes), desc=desc, disable=not progress, file=sys.stderr)
    if workers <= 1:
        _init_worker(spec, decoder, cfg, threads=1)
        for i, (t, s) in enumerate(episodes):
            results[i] = _run_one(t, s)
            bar.update(1)
            bar.set_postfix(success=sum(r["success"] for r in results.values()))
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker,
                                 initargs=(spec, decoder, cfg, 1, os.getpid())) as pool:
            futs = {pool.submit(_run_one, t, s): i for i, (t, s) in enumerate(episodes)}
            for f in as_completed(futs):
                results[futs[f]] = f.result()
                bar.update(1)
                bar.set_postfix(success=sum(r["success"] for r in results.values()))
    bar.close()
    return [results[i] for i in range(len(episodes))]


def approach_summary(results: list[dict]) -> dict[str, int]:
    """Over the arms the expert sends to an object: how many came closest on their approach (until the gripper is
    first commanded closed) to that object ("own"), to the other arm's ("other"), or to one no arm should take
    ("distractor"); a wrong object is a failed grasp that no grasp correction mends."""
    out = {"own": 0, "other": 0, "distractor": 0}
    for r in results:
        app = r.get("approach", {})
        wanted = {a["expert"] for a in app.values() if a["expert"] is not None}
        for a in app.values():
            if a["expert"] is not None:
                out["own" if a["closest"] == a["expert"] else "other" if a["closest"] in wanted else "distractor"] += 1
    return out


def summarize(results: list[dict]) -> dict:
    out = {"all": success_summary(results)}
    for t in dict.fromkeys(r["task"] for r in results):
        rs = [r for r in results if r["task"] == t]
        out[t] = success_summary(rs)
        # a task's sub-goals may differ by seed (shelf_placement picks its blocks): count each over the
        # episodes that have it
        keys = list(dict.fromkeys(k for r in rs for k in r["stages"]))
        out[t]["stages"] = {k: sum(r["stages"][k] for r in rs if k in r["stages"]) for k in keys}
        out[t]["stages_of"] = {k: sum(k in r["stages"] for r in rs) for k in keys}
        objs = list(dict.fromkeys(k for r in rs for k in r["closest_tcp_m"]))
        out[t]["closest_tcp_m_median"] = {k: float(np.median([r["closest_tcp_m"][k] for r in rs
                                                              if k in r["closest_tcp_m"]])) for k in objs}
        out[t]["approach"] = approach_summary(rs)
    wall = [r["wall_s"] / max(r["steps"], 1) for r in results]
    out["timing"] = {"wall_s_per_episode_median": float(np.median([r["wall_s"] for r in results])),
                     "wall_ms_per_step_median": 1000 * float(np.median(wall)),
                     "policy_s_per_episode_median": float(np.median([r["policy_s"] for r in results]))}
    return out


def format_report(info: PolicyInfo, cfg: RolloutConfig, results: list[dict], summary: dict) -> str:
    lines = [f"wayvla-eval: {info.spec} ({info.config}, {info.conditioning} conditioning, {info.decoder})",
             f"path: {PATH}; replan={cfg.replan}" + ("; endpoint erased (q~ := s)" if cfg.erase_endpoint else "")
             + f"; planner={cfg.planner}, executor={cfg.executor}"
             + (f", expert flow samples averaged: {cfg.expert_samples}" if cfg.expert_samples > 1 else "")]
    for t, s in summary.items():
        if t in ("all", "timing"):
            continue
        lo, hi = s["success_ci95"]
        fails = ", ".join(f"{k} {v}" for k, v in s["failures"].items()) or "none"
        lines.append(f"{t}: success {s['successes']}/{s['episodes']} = {100 * s['success_rate']:.1f}% "
                     f"(95% CI {100 * lo:.0f}-{100 * hi:.0f}%), timeouts {s['failures'].get('timeout', 0)}; "
                     f"failures: {fails}")
        reached = ", ".join(f"{k} {v}/{s['stages_of'][k]}" for k, v in s["stages"].items())
        lines.append(f"  {t} sub-goals reached: {reached}"
                     + "; closest TCP (median): " + ", ".join(f"{k} {100 * v:.1f} cm"
                                                             for k, v in s["closest_tcp_m_median"].items()))
        a = s["approach"]
        if sum(a.values()):
            lines.append(f"  {t} arms' closest object: their own {a['own']}, the other arm's {a['other']}, "
                         f"a distractor {a['distractor']} (of {sum(a.values())} arms the expert sends to one)")
    ev = {k: sum(r[k] for r in results) for k in ("plans", "plans_rejected", "segments", "nan_actions",
                                                  "expert_errors", "clamped_commands", "commands_out_of_limits")}
    lines.append("events: " + ", ".join(f"{k} {v}" for k, v in ev.items())
                 + f", max command step {max(r['max_command_step_ratio'] for r in results):.2f} x v_max*dt")
    tm = summary["timing"]
    lines.append(f"timing: {tm['wall_s_per_episode_median']:.2f} s/episode median "
                 f"({tm['wall_ms_per_step_median']:.1f} ms per control step, policy "
                 f"{tm['policy_s_per_episode_median']:.2f} s/episode)")
    a = summary["all"]
    lines.append(f"success_rate: {100 * a['success_rate']:.1f} %")
    return "\n".join(lines)


def add_common_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                    help="episodes in parallel processes (default min(2, cores))")
    ap.add_argument("--replan", default="plan", choices=REPLAN,
                    help="plan: a new plan when the plan is used up (paper, sim); receding: after its first segment")
    ap.add_argument("--step-budget", type=int, default=None, help="control steps per episode (default: the task's)")
    ap.add_argument("--image-size", type=int, default=224, help="rendered camera size, px (the demos' size)")
    ap.add_argument("--denoise-steps", type=int, default=None,
                    help="the expert's Euler steps (default: the checkpoint's num_denoise_steps)")
    ap.add_argument("--compile", default="eager", choices=PLANNER_COMPILE_MODES,
                    help="onnx: the planner's decode passes and the expert's Euler step through ONNX Runtime, as the "
                         "nodes run them by default (the same results within float rounding; eager: the reference)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wayvla-eval", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True,
                    help="policy spec: a checkpoint directory, '' (bundled) or random:<config>[:mode]")
    ap.add_argument("--task", nargs="+", required=True, help="task name(s), or 'all'")
    ap.add_argument("--seeds", type=int, default=50, help="the first N of each task's fixed evaluation seeds")
    ap.add_argument("--seed-start", type=int, default=None,
                    help="run N tuning seeds from this one instead of the evaluation seeds")
    ap.add_argument("--decoder", default=None, choices=("block_ar", "token_ar"),
                    help="default: the checkpoint's training decoder")
    ap.add_argument("--erase-endpoint", action="store_true", help="q~_i := s_i for every segment (for U)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the text report")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON report to this file")
    ap.add_argument("--planner", default="policy", choices=PLANNERS,
                    help="scripted: the oracle plan from the scripted expert's trajectory (ablation)")
    ap.add_argument("--executor", default="policy", choices=EXECUTORS,
                    help="interpolate: linear interpolation to each waypoint instead of the expert (ablation)")
    add_common_args(ap)
    ap.add_argument("--temperature", type=float, default=0.0, help="the planner's sampling temperature; 0 = greedy")
    ap.add_argument("--waypoint-pull", type=float, default=0.0,
                    help="move the expert's actions this fraction of their endpoint error toward each waypoint (0..1)")
    ap.add_argument("--expert-samples", type=int, default=1,
                    help="flow samples averaged per expert call (default 1: the paper's single draw)")
    ap.add_argument("--value-bins", default="mode", choices=VALUE_BINS,
                    help="the planner's greedy value bins: the most probable (argmax) or the median")
    a = ap.parse_args(argv)
    from wayvla_sim.tasks import TASKS

    tasks = list(TASKS) if a.task == ["all"] else a.task
    cfg = RolloutConfig(a.replan, a.erase_endpoint, a.step_budget, a.image_size, a.planner, a.executor,
                     a.denoise_steps, a.temperature, a.waypoint_pull, a.expert_samples, a.value_bins, a.compile)
    episodes = episode_list(tasks, a.seeds, a.seed_start)
    try:  # fails fast on a bad checkpoint, before any worker starts
        _, _, info = load_policy(a.checkpoint, a.decoder)
    except PolicySpecError as e:
        ap.error(f"--checkpoint: {e}")
    results = evaluate(a.checkpoint, episodes, cfg, a.workers, a.decoder)
    summary = summarize(results)
    report = {"mode": "in_process", "path": PATH, "policy": asdict(info), "config": asdict(cfg),
              "summary": summary, "episodes": results}
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1) if a.json else format_report(info, cfg, results, summary))
    return 0


__all__ = ["EpisodeRunner", "RolloutConfig", "evaluate", "load_policy", "summarize", "utility", "main"]

if __name__ == "__main__":
    sys.exit(main())
