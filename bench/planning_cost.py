"""Planning cost: Token-AR vs Block-AR on the same model and the same inputs (paper Table 3A, Fig. 2(c)).

For each robot profile, one randomly initialized planner of the chosen config decodes max-length plans (M = 7
blocks; the d = 0 code is masked so that both decoders do the full, worst-case work) from the same observation,
Token-AR and Block-AR interleaved in alternating order. Prints passes, plan latency (median and IQR), the
prefill and per-pass times, where Block-AR's time goes, with ``--threads 1`` also the plans' thread CPU time
(less sensitive to other jobs on a shared machine), and the Token-AR / Block-AR latency ratio, dual_arm last.

    python bench/planning_cost.py [--config small] [--repeats 15] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from wayvla_core.models.configs import get_config
from wayvla_core.models.planner import PlannerModel, num_params
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer
from wayvla_core.types import Observation


def build(config: str, profile: str, seed: int = 0) -> tuple[PlannerModel, Observation]:
    cfg = get_config(config, profile)
    p = get_profile(profile)
    tok = WaypointTokenizer(p, NormStats(-np.ones(p.n_config), np.ones(p.n_config)), cfg.backbone.vocab_size)
    torch.manual_seed(seed)
    model = PlannerModel(cfg, tok).eval()
    rng = np.random.default_rng(seed)
    obs = Observation(
        images={c: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for c in cfg.cameras},
        state=np.concatenate([rng.uniform(-0.5, 0.5, p.n_config), np.full(p.n_gripper, 0.085)]),
        instruction="put the pepper in the left box and the banana in the right box",  # a sim task
    )
    return model, obs


def iqr(x: list[float]) -> float:
    q1, q3 = np.percentile(x, [25, 75])
    return float(q3 - q1)


def run(config: str, profile: str, repeats: int, warmup: int) -> float:
    model, obs = build(config, profile)
    x = model.prepare([obs])
    decoders = ("token_ar", "block_ar")
    lat: dict[str, list[float]] = {d: [] for d in decoders}
    cpu: dict[str, list[float]] = {d: [] for d in decoders}  # this thread's CPU time: robust to a busy machine
    prefill: dict[str, list[float]] = {d: [] for d in decoders}
    per_pass: dict[str, list[float]] = {d: [] for d in decoders}
    shares: list[tuple[float, float]] = []  # Block-AR: (prefill, block passes) / plan latency, per plan
    passes: dict[str, int] = {}
    for r in range(warmup + repeats):
        for d in decoders if r % 2 == 0 else decoders[::-1]:  # interleaved, alternating order
            t0, c0 = time.perf_counter(), time.thread_time()
            res = model.decode(x, d, allow_end=False)
            dt, dc = time.perf_counter() - t0, time.thread_time() - c0
            if r >= warmup:
                lat[d].append(dt)
                cpu[d].append(dc)
                prefill[d].append(res.pass_times_s[0])
                per_pass[d].extend(res.pass_times_s[1:])
                passes[d] = res.passes
                if d == "block_ar":
                    shares.append((res.pass_times_s[0] / dt, sum(res.pass_times_s[1:]) / dt))
    tag = f"{profile}_{config}"
    print(f"params_{tag}: {num_params(model) / 1e6:.2f} M")
    print(f"prefix_tokens_{tag}: {model.prefill(x).pad.shape[1]} tokens")
    for d in decoders:
        m = float(np.median(lat[d])) * 1e3
        print(f"passes_{d}_{tag}: {passes[d]} passes")
        print(f"prefill_{d}_{tag}: {np.median(prefill[d]) * 1e3:.2f} ms")
        print(f"pass_{d}_{tag}: {np.median(per_pass[d]) * 1e3:.2f} ms")
        print(f"plan_latency_{d}_{tag}: {m:.1f} ms (IQR {iqr(lat[d]) * 1e3:.1f} ms, "
              f"min {min(lat[d]) * 1e3:.1f}, max {max(lat[d]) * 1e3:.1f}, n={len(lat[d])})")
    b = float(np.median(lat["block_ar"]))
    sh = np.median(np.array(shares), axis=0)
    print(f"block_ar_share_prefill_{tag}: {100 * sh[0]:.0f} %")
    print(f"block_ar_share_block_passes_{tag}: {100 * sh[1]:.0f} %")
    print(f"block_ar_share_other_{tag}: {100 * (1 - sh.sum()):.0f} % (plan assembly, Python between passes)")
    if torch.get_num_threads() == 1:  # with one thread, thread CPU time is the compute the plan took
        for d in decoders:
            print(f"plan_cpu_time_{d}_{tag}: {np.median(cpu[d]) * 1e3:.1f} ms (IQR {iqr(cpu[d]) * 1e3:.1f} ms)")
        cr = np.median(cpu["token_ar"]) / np.median(cpu["block_ar"])
        print(f"cpu_time_ratio_token_ar_over_block_ar_{tag}: {cr:.1f} x")
    ratio = float(np.median(lat["token_ar"])) / b
    print(f"latency_ratio_token_ar_over_block_ar_{tag}: {ratio:.1f} x")
    return ratio


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="small", help="tiny | small | pi05 (pi05 needs ~12 GB and minutes)")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (1: on a shared 2-core machine a second thread spins against other jobs)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"threads: {a.threads}")
    ratios = {}
    with torch.inference_mode():
        for profile in ("libero", "dual_arm"):
            ratios[profile] = run(a.config, profile, a.repeats, a.warmup)
    print(f"latency_ratio_libero_{a.config}: {ratios['libero']:.1f} x")
    print(f"latency_ratio_dual_arm_{a.config}: {ratios['dual_arm']:.1f} x")


if __name__ == "__main__":
    main()
