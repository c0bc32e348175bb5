"""Planning cost: Token-AR vs Block-AR on the same model and the same inputs (paper Table 3A, Fig. 2(c)).

For each robot profile, one randomly initialized planner of the chosen config decodes max-length plans (M = 7
blocks; the d = 0 code is masked so that both decoders do the full, worst-case work) from the same observation,
Token-AR and Block-AR interleaved in alternating order. Prints passes, plan latency (median and IQR), the
prefill and per-pass times, where Block-AR's time goes, with ``--threads 1`` also the plans' thread CPU time
(less sensitive to other jobs on a shared machine), and the Token-AR / Block-AR latency ratio, dual_arm last.

Beside each latency its floor (``bench/_floor.py``): the call's matrix products alone, run back to back in the
same rounds (interleaved with the plans, so under the same load); ``*_over_floor`` = median latency / median floor.

Then the same plans with the prefill and the decode passes through ONNX Runtime (``PlannerModel.compile_passes
("onnx")``, the planner node's ``planner_compile:=onnx``), both decoders alike, in the same rounds: ``*_onnx_*`` rows,
the eager/onnx ratio of each decoder and the Token-AR / Block-AR ratio with both on ONNX Runtime (``--no-onnx`` skips
them).

    python bench/planning_cost.py [--config small] [--repeats 15] [--threads 1] [--no-onnx]
"""

from __future__ import annotations

import argparse
import os
import time

import _floor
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


def token_ar_passes(model: PlannerModel, blocks: int) -> tuple[list[int], list[str]]:
    """The tokens fed to each Token-AR pass (a structural token joins the next pass) and the family it reads."""
    fed, fams, pending = [], [], 1
    for _ in range(blocks):
        for j in range(1, model.L):
            if model.families[j] == "dur":
                pending += 1
                continue
            fed.append(pending)
            fams.append(model.families[j])
            pending = 1
        pending += 1  # the next block's <wp>
    return fed, fams


def floors(model: PlannerModel, prefix_len: int) -> dict[str, tuple[_floor.Floor, int]]:
    """Floors of the prefill, a whole plan of each decoder, one Token-AR pass (one token, mid-plan) and one
    Block-AR pass (mid-plan)."""
    cfg, L, M = model.cfg, model.L, model.M
    size = {f: len(getattr(model, f"head_{f}")) for f in model.readout}
    fed, fams = token_ar_passes(model, M)
    readout = [(len(idx), size[f]) for f, idx in model.readout.items()]
    mid = prefix_len + (M // 2) * L
    calls = {
        "prefill": _floor.prefill(cfg, prefix_len),
        "plan_token_ar": _floor.token_ar_plan(cfg, prefix_len, fed, [size[f] for f in fams]),
        "plan_block_ar": _floor.block_ar_plan(cfg, prefix_len, L, M, readout),
        "pass_token_ar": _floor.gemma_pass(cfg.backbone, 1, mid) + _floor.head(cfg, 1, [size["value"]]),
        "pass_block_ar": _floor.gemma_pass(cfg.backbone, L, mid + L) + [_floor.Gemm(r, cfg.backbone.width, f)
                                                                        for r, f in readout],
    }
    return {k: (_floor.Floor(g), _floor.flops(g)) for k, g in calls.items()}


def run(config: str, profile: str, repeats: int, warmup: int, onnx: bool) -> float:
    model, obs = build(config, profile)
    x = model.prepare([obs])
    decoders = ("token_ar", "block_ar", "token_ar_onnx", "block_ar_onnx") if onnx else ("token_ar", "block_ar")
    model.compile_passes("onnx")  # the prefill's export and each pass length's; the eager rows set them aside
    exported, model.__dict__["compiled_passes"] = model.compiled_passes, None
    exported_prefill, model.__dict__["compiled_prefill"] = model.compiled_prefill, None
    export_s: dict[str, float] = {}
    lat: dict[str, list[float]] = {d: [] for d in decoders}
    cpu: dict[str, list[float]] = {d: [] for d in decoders}  # this thread's CPU time: robust to a busy machine
    prefill: dict[str, list[float]] = {d: [] for d in decoders}
    per_pass: dict[str, list[float]] = {d: [] for d in decoders}
    shares: list[tuple[float, float]] = []  # Block-AR: (prefill, block passes) / plan latency, per plan
    passes: dict[str, int] = {}
    P = model.prefill(x).pad.shape[1]
    fl = floors(model, P)
    fl_t: dict[str, list[float]] = {k: [] for k in fl}
    fl_c: dict[str, list[float]] = {k: [] for k in fl}  # the floors' thread CPU time
    pre_cpu: list[float] = []  # the prefill's thread CPU time (alone)
    for r in range(warmup + repeats):
        for d in decoders if r % 2 == 0 else decoders[::-1]:  # interleaved, alternating order
            model.__dict__["compiled_passes"] = exported if d.endswith("_onnx") else None
            model.__dict__["compiled_prefill"] = exported_prefill if d.endswith("_onnx") else None
            t0, c0 = time.perf_counter(), time.thread_time()
            res = model.decode(x, d.removesuffix("_onnx"), allow_end=False)
            dt, dc = time.perf_counter() - t0, time.thread_time() - c0
            export_s.setdefault(d, dt)  # the first plan of a variant: its passes' export
            if r >= warmup:
                lat[d].append(dt)
                cpu[d].append(dc)
                prefill[d].append(res.pass_times_s[0])
                per_pass[d].extend(res.pass_times_s[1:])
                passes[d] = res.passes
                if d == "block_ar":  # eager
                    shares.append((res.pass_times_s[0] / dt, sum(res.pass_times_s[1:]) / dt))
        for k, (f, _) in fl.items():  # the floors in the same round, under the same load
            t0, c0 = time.perf_counter(), time.thread_time()
            f.run()
            if r >= warmup:
                fl_t[k].append(time.perf_counter() - t0)
                fl_c[k].append(time.thread_time() - c0)
        model.__dict__["compiled_prefill"] = None  # the eager prefill's CPU time
        c0 = time.thread_time()
        model.prefill_fast(x)
        if r >= warmup:
            pre_cpu.append(time.thread_time() - c0)
    model.__dict__["compiled_prefill"], model.__dict__["compiled_passes"] = exported_prefill, exported  # the status
    tag = f"{profile}_{config}"
    print(f"params_{tag}: {num_params(model) / 1e6:.2f} M")
    print(f"prefix_tokens_{tag}: {P} tokens")
    for d in decoders:
        m = float(np.median(lat[d])) * 1e3
        print(f"passes_{d}_{tag}: {passes[d]} passes")
        print(f"prefill_{d}_{tag}: {np.median(prefill[d]) * 1e3:.2f} ms")
        print(f"pass_{d}_{tag}: {np.median(per_pass[d]) * 1e3:.2f} ms")
        print(f"plan_latency_{d}_{tag}: {m:.1f} ms (IQR {iqr(lat[d]) * 1e3:.1f} ms, "
              f"min {min(lat[d]) * 1e3:.1f}, max {max(lat[d]) * 1e3:.1f}, n={len(lat[d])})")
    both = prefill["token_ar"] + prefill["block_ar"]
    _floor.report(f"prefill_{tag}", both, fl_t["prefill"], fl["prefill"][1])
    for d in decoders:
        f = d.removesuffix("_onnx")  # the same floors: the same matrix products
        _floor.report(f"pass_{d}_{tag}", per_pass[d], fl_t[f"pass_{f}"], fl[f"pass_{f}"][1])
        _floor.report(f"plan_latency_{d}_{tag}", lat[d], fl_t[f"plan_{f}"], fl[f"plan_{f}"][1])
    if torch.get_num_threads() == 1:  # CPU time: what the call costs on a core of its own (a shared machine)
        _floor.report(f"prefill_cpu_time_{tag}", pre_cpu, fl_c["prefill"], fl["prefill"][1])
        for d in decoders:
            f = d.removesuffix("_onnx")
            pass_cpu = (np.array(cpu[d]) - np.median(pre_cpu)) / (passes[d] - 1)
            _floor.report(f"pass_cpu_time_{d}_{tag}", pass_cpu, fl_c[f"pass_{f}"], fl[f"pass_{f}"][1])
            _floor.report(f"plan_cpu_time_{d}_{tag}", cpu[d], fl_c[f"plan_{f}"], fl[f"plan_{f}"][1])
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
    if onnx:
        model.__dict__["compiled_passes"] = exported
        print(f"onnx_export_{tag}: {model.compile_status}")
        for d in ("token_ar", "block_ar"):
            r = np.median(lat[d]) / np.median(lat[f"{d}_onnx"])
            print(f"plan_latency_eager_over_onnx_{d}_{tag}: {r:.2f} x (first plan, with its export: "
                  f"{export_s[f'{d}_onnx']:.1f} s)")
        r = np.median(lat["token_ar_onnx"]) / np.median(lat["block_ar_onnx"])
        print(f"latency_ratio_token_ar_over_block_ar_onnx_{tag}: {r:.1f} x")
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
    ap.add_argument("--no-onnx", dest="onnx", action="store_false",
                    help="skip the plans with their passes through ONNX Runtime (planner_compile:=onnx)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"threads: {a.threads}")
    print(f"load_average: {' '.join(f'{v:.1f}' for v in os.getloadavg())} on {os.cpu_count()} CPUs "
          "(a shared machine: wall times include waiting for a core)")
    ratios = {}
    with torch.inference_mode():
        for profile in ("libero", "dual_arm"):
            ratios[profile] = run(a.config, profile, a.repeats, a.warmup, a.onnx)
    print(f"latency_ratio_libero_{a.config}: {ratios['libero']:.1f} x")
    print(f"latency_ratio_dual_arm_{a.config}: {ratios['dual_arm']:.1f} x")


if __name__ == "__main__":
    main()
