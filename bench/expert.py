"""Per-segment latency of the action expert: one prefix prefill + N Euler denoising steps (paper §5: 160 ms on its GPU
for the 300M expert; our target: under one 30 Hz control period, 33 ms, so the executor never stalls a tick).

    python bench/expert.py [--config small] [--repeats 30] [--threads 1] [--device cpu] [--frame 480x640]

Measures through the policy object a node calls (Executor.actions: image resize/normalization, tokenization,
prefill, denoising, unnormalization) for each conditioning mode side by side, and the planner-prefix reuse of a
plan's first segment. `*_cpu_time` is the process's CPU time per segment (with --threads 1 it is what the wall
time would be on an otherwise idle core; wall times on a shared machine include waiting for the CPU; the load
average is printed). Beside the latencies their floors (``bench/_floor.py``: the segment's matrix products alone, run
in the same rounds): ``*_floor`` and ``*_over_floor`` (median / median; wall and CPU time). Then the ngm expert with
its Euler steps compiled (``Executor.compile``, the executor node's ``expert_compile``): torch.compile of one step
(``step``) and of all steps as one graph (``loop``), and one step exported to ONNX and run by ONNX Runtime
(``onnx``), each alternated call by call with the eager one: ``ngm_compiled_<mode>_*`` and the eager/compiled ratio
of those pairs (``--compile-modes`` picks them, ``--no-compile`` skips them). Prints `name:
value unit` lines, the headline (small, ngm, eager as the nodes run it by default, wall-clock median) last.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import _floor
import numpy as np
import torch

from wayvla_core.policy import Executor, Planner, random_init
from wayvla_core.types import COMPILE_MODES, Observation, Waypoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--profile", default="dual_arm")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="2+ threads spin-wait badly on a shared machine")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--frame", default="480x640", help="HxW of the camera frames fed to the policy, which resizes them "
                                                      "(a real camera's 480x640; the sim renders 224x224)")
    ap.add_argument("--no-compile", dest="compile", action="store_false",
                    help="skip the compiled denoising rows (torch.compile: the executor node's expert_compile step / "
                         "loop / onnx)")
    ap.add_argument("--compile-modes", nargs="+", default=["step", "loop", "onnx"], choices=COMPILE_MODES[1:],
                    help="which compiled modes to measure (loop's first compile on a machine takes minutes)")
    a = ap.parse_args()
    try:
        frame = tuple(int(v) for v in a.frame.lower().split("x"))
        if len(frame) != 2 or min(frame) < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--frame must be HxW, e.g. 480x640, got {a.frame!r}")
    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    rng = np.random.default_rng(0)
    results: dict[str, list[float]] = {}
    floors: dict[str, tuple] = {}
    compiled: dict[str, tuple[float, str]] = {}  # mode -> (compile s, status)
    for mode in ("suffix", "naive", "ngm"):
        model = random_init(a.config, a.profile, conditioning=mode)
        planner = Planner(model, device=dev)
        ex = Executor.sharing(planner, steps=a.steps, seed=0)
        p = model.profile
        lim = p.limits()
        state = (lim.position_lo + lim.position_hi) / 2
        obs = Observation({c: rng.integers(0, 255, (*frame, 3), dtype=np.uint8) for c in model.cfg.cameras},
                          state, "put the pepper on the shelf")
        wp = Waypoint(state[: p.n_config] + 0.05, np.array([False] * p.n_gripper), 12)
        P = ex.prefix(obs).cache.pad.shape[1]
        pre_g, den_g = _floor.prefill(model.cfg, P), _floor.expert_denoise(model.cfg, P, a.steps)
        fl = {"total": _floor.Floor(pre_g + den_g, device=dev), "prefix": _floor.Floor(pre_g, device=dev),
              "denoise": _floor.Floor(den_g, device=dev)}
        tot, pre, den, cpu = [], [], [], []
        fl_t: dict[str, list[float]] = {k: [] for k in fl}
        fl_c: dict[str, list[float]] = {k: [] for k in fl}
        for i in range(a.warmup + a.repeats):
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            ex.actions(obs, None, state, wp)
            sync()
            if i >= a.warmup:
                tot.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                pre.append(ex.last_timing["prefix_s"])
                den.append(ex.last_timing["denoise_s"])
            for k, f in fl.items():  # the floors in the same round (same load)
                t0, c0 = time.perf_counter(), time.process_time()
                f.run()
                if i >= a.warmup:
                    fl_t[k].append(time.perf_counter() - t0)
                    fl_c[k].append(time.process_time() - c0)
        results[f"{mode}_total"], results[f"{mode}_prefix"], results[f"{mode}_denoise"] = tot, pre, den
        results[f"{mode}_total_cpu_time"] = cpu  # CPU seconds of this process: the wall time on an idle core
        floors[mode] = (fl, fl_t, fl_c)
        if mode == "ngm":
            planner.plan(obs)
            reuse = []
            for _ in range(a.repeats):
                sync()
                t0 = time.perf_counter()
                ex.actions(obs, None, state, wp, prefix=planner.last_prefix)
                sync()
                reuse.append(time.perf_counter() - t0)
            results["ngm_first_segment_reused_prefix"] = reuse
            if a.compile:  # the executor node's expert_compile: each mode's calls alternated with eager ones
                for cmode in a.compile_modes:
                    compiled[cmode] = compiled_rows(ex, obs, state, wp, cmode, fl, fl_t, results, a)
    n_params = sum(p.numel() for p in model.expert.parameters())
    print(f"load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs")
    print(f"config: {a.config} ({a.profile}), expert {n_params / 1e6:.2f}M params, {a.steps} Euler steps, "
          f"{a.threads} thread(s), device {dev}, {a.repeats} repeats, {frame[0]}x{frame[1]} frames")
    head = "ngm_total"
    order = [k for k in results if k != head] + [head]
    for k in order:
        if k == head:
            for cmode, (compile_s, status) in compiled.items():
                r = np.asarray(results[f"ngm_eager_vs_{cmode}_total"]) / np.asarray(
                    results[f"ngm_compiled_{cmode}_total"])  # pairs measured back to back
                print(f"expert_{a.config}_ngm eager/compiled_{cmode} ratio: {np.median(r):.2f} x "
                      f"(p10..p90 {np.percentile(r, 10):.2f}..{np.percentile(r, 90):.2f})")
                print(f"expert_{a.config}_ngm compiled_{cmode} compile time: {compile_s:.1f} s (first call of this "
                      f"process; {status})")
        v = np.asarray(results[k]) * 1e3
        med = statistics.median(v)
        print(f"expert_{a.config}_{k}_p10_p90: {np.percentile(v, 10):.2f}..{np.percentile(v, 90):.2f} ms")
        print(f"expert_{a.config}_{k}_median: {med:.2f} ms")
        mode, _, part = k.partition("_")
        fl, fl_t, fl_c = floors.get(mode, (None, None, None))
        if fl is not None and part in fl:
            _floor.report(f"expert_{a.config}_{k}", results[k], fl_t[part], fl[part].flops)
        if fl is not None and part.endswith("total_cpu_time") and a.threads == 1:
            _floor.report(f"expert_{a.config}_{k}", results[k], fl_c["total"], fl["total"].flops)


def compiled_rows(ex: Executor, obs: Observation, state: np.ndarray, wp: Waypoint, cmode: str, fl: dict,
                  fl_t: dict, results: dict, a: argparse.Namespace) -> tuple[float, str]:
    """The ngm expert with its Euler steps compiled (``cmode``; ``onnx``: its prefix exported too), each call beside
    an eager one and the floors: ``ngm_compiled_<cmode>_*`` rows (total, prefix, denoise, CPU time) and the eager
    totals of the same pairs."""
    model = ex.model
    ex.compile(cmode)
    t0 = time.perf_counter()
    ex.actions(obs, None, state, wp)  # compiles (torch.compile: cached on disk after the first run on a machine)
    compile_s = time.perf_counter() - t0
    status = ex.compile_status
    compiled = (model.expert.compiled, model.planner.compiled_prefill)
    tot_e, tot_c, pre_c, den_c, cpu_c = [], [], [], [], []
    for i in range(a.warmup + a.repeats):
        for arm, out in (((None, None), tot_e), (compiled, tot_c)) if i % 2 else \
                ((compiled, tot_c), ((None, None), tot_e)):
            model.expert.__dict__["compiled"], model.planner.__dict__["compiled_prefill"] = arm
            t0, c0 = time.perf_counter(), time.process_time()
            ex.actions(obs, None, state, wp)
            if i >= a.warmup:
                out.append(time.perf_counter() - t0)
                if arm is compiled:
                    cpu_c.append(time.process_time() - c0)
                    pre_c.append(ex.last_timing["prefix_s"])
                    den_c.append(ex.last_timing["denoise_s"])
        for k in ("total", "prefix", "denoise"):  # the floors of these rounds
            t0 = time.perf_counter()
            fl[k].run()
            if i >= a.warmup:
                fl_t.setdefault(f"compiled_{cmode}_{k}", []).append(time.perf_counter() - t0)
    model.expert.__dict__["compiled"] = model.planner.__dict__["compiled_prefill"] = None
    for k in ("total", "prefix", "denoise"):
        fl[f"compiled_{cmode}_{k}"] = fl[k]
    results[f"ngm_compiled_{cmode}_prefix"] = pre_c
    results[f"ngm_compiled_{cmode}_denoise"], results[f"ngm_compiled_{cmode}_total_cpu_time"] = den_c, cpu_c
    results[f"ngm_eager_vs_{cmode}_total"], results[f"ngm_compiled_{cmode}_total"] = tot_e, tot_c
    return compile_s, status


if __name__ == "__main__":
    main()
