"""Success rate of the scripted experts over each task's 50 evaluation seeds (or the first ``--seeds N``).

    python bench/scripted_experts.py [--seeds N] [--tasks pepper_banana ...]

Prints ``<task> success: 0.96`` per task and the mean over tasks last; failed seeds are listed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from wayvla_sim.scripted import run_episode
from wayvla_sim.sim import TASKS, DualArmSim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=50, help="evaluation seeds per task (first N of the 50)")
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = ap.parse_args()
    if not 1 <= args.seeds <= 50:
        ap.error(f"--seeds must be in 1..50, got {args.seeds}")
    sim = DualArmSim(cameras=())
    rates = []
    for task in args.tasks:
        seeds = TASKS[task]().eval_seeds[:args.seeds]
        ok, steps, failed = [], [], []
        t0 = time.perf_counter()
        for s in tqdm(seeds, desc=task):
            success, n = run_episode(sim, task, s)
            ok.append(success)
            steps.append(n)
            if not success:
                failed.append(s)
        wall = time.perf_counter() - t0
        print(f"{task} failed seeds: {failed}")
        print(f"{task} episode steps median: {np.median(steps):.0f} steps (spread {min(steps)}-{max(steps)}, "
              f"budget {TASKS[task]().step_budget})")
        print(f"{task} wall time per episode: {wall / len(seeds):.2f} s")
        print(f"{task} success: {np.mean(ok):.2f}")
        rates.append(np.mean(ok))
    print(f"mean success: {np.mean(rates):.2f}")


if __name__ == "__main__":
    main()
