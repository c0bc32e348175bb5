"""pi0.5-sized inference on a CUDA GPU: plan latency (Block-AR, Token-AR) and the expert per segment, against the
memory-bandwidth floor.

The ``pi05`` config (SigLIP So400m/14 + Gemma-2B backbone + the Gemma-300M action expert), random weights, bf16,
built on the GPU; one observation (random 224 x 224 images, a fixed 20-token instruction: no tokenizer file is
needed). Decoding runs the inference path of ``PlannerModel.decode`` (preallocated KV cache, fused derived
weights) with fixed-horizon plans (M = 7 blocks, the d = 0 code masked), the expert ``Executor.actions`` (prefill +
10 Euler steps) and its denoising alone over a reused prefix. Calls are interleaved, CUDA-synchronized, repeated.

Floor: a decode step of a 2B model on one sequence is bound by reading its weights, so each pass is charged its
weight bytes (every matrix of the layers it runs, the LM-head rows it reads) at the card's memory bandwidth,
measured here (a device-to-device copy: read + write); ``*_floor`` and ``*_over_floor`` beside each latency, the
FLOPs too. CUDA graphs are not used: each figure is the eager inference path.

    python bench/gpu.py [--profile libero] [--repeats 10]                  # needs a CUDA GPU (~8 GB)
    python bench/gpu.py --device cpu --config tiny --dtype float32          # the same logic on a CPU (a test)
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import _floor
import numpy as np
import torch

from wayvla_core.models.configs import get_config
from wayvla_core.models.vla import WayvlaModel
from wayvla_core.policy import Executor, Planner
from wayvla_core.types import Observation, Waypoint

DTYPES = {"bf16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}


class FixedTokens:
    """A stand-in instruction tokenizer: the same ``n`` ids for any text (pi05's SentencePiece model is a file the
    user supplies; the cost does not depend on which ids they are)."""

    def __init__(self, max_len: int, n: int = 20, vocab: int = 257152):
        self.max_len, self.n = max_len, min(n, max_len)
        self.ids = (np.arange(self.n) * 7919 % (vocab - 1) + 1).astype(np.int64)

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        ids = np.zeros(self.max_len, dtype=np.int64)
        ids[: self.n] = self.ids
        pad = np.ones(self.max_len, dtype=bool)
        pad[: self.n] = False
        return ids, pad


def build(config: str, profile: str, device: torch.device, dtype: torch.dtype) -> WayvlaModel:
    """Random weights, initialized where they run (pi05 in float32 is 13 GB: on the GPU, not the host), then cast."""
    cfg = get_config(config, profile)
    torch.manual_seed(0)
    with torch.device(device):
        text = FixedTokens(cfg.max_text_len, vocab=cfg.backbone.vocab_size) if config == "pi05" else None
        model = WayvlaModel(cfg, text_tokenizer=text).eval()
    return model.to(device, dtype)


def nbytes(params: Sequence[torch.Tensor] | torch.nn.Module) -> int:
    ps = params.parameters() if isinstance(params, torch.nn.Module) else params
    return sum(p.numel() * p.element_size() for p in ps)


def pass_bytes(model: WayvlaModel) -> dict[str, int]:
    """Weight bytes each call reads once: the prefill (vision tower + projector + backbone layers), a Block-AR pass
    (the layers + the three families' head rows), a Token-AR pass (the layers + one family's rows, on average),
    an expert step (its blocks + action in/out) and its per-segment part (the time MLP, every norm's modulation)."""
    pm, ex = model.planner, model.expert
    el = pm.backbone.embed_tokens.weight.element_size()
    w = pm.backbone.cfg.width
    layers = nbytes(pm.backbone.layers) + nbytes([pm.backbone.norm.weight])
    fam = {f: len(getattr(pm, f"head_{f}")) * w * el for f in pm.readout}
    per_slot = [fam[f] for f in pm.families if f in fam]
    ada = [p for b in ex.blocks for n in (b.input_layernorm, b.post_attention_layernorm) for p in n.parameters()]
    step = nbytes(ex.blocks) - nbytes(ada) + nbytes(ex.action_in) + nbytes(ex.action_out)  # AdaRMS: per segment
    ada += list(ex.final_norm.parameters())
    return {
        "prefill": nbytes(pm.vision) + layers,
        "pass_block_ar": layers + sum(fam.values()),
        "pass_token_ar": layers + int(np.mean(per_slot)),
        "expert_step": step,
        "expert_segment_once": nbytes(ex.time_in) + nbytes(ex.time_out) + nbytes(ada),
    }


def bandwidth(device: torch.device, mib: int = 1024, repeats: int = 5) -> float:
    """Bytes per second of a device-to-device copy (each byte read once and written once)."""
    n = mib * 2**20
    a = torch.empty(n, dtype=torch.uint8, device=device)
    b = torch.empty_like(a)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    b.copy_(a)
    sync()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        b.copy_(a)
        sync()
        best = min(best, time.perf_counter() - t0)
    return 2 * n / best


def line(name: str, seconds: Sequence[float], floor_s: float, gflop: float | None = None) -> None:
    v = np.asarray(seconds) * 1e3
    q1, q3 = np.percentile(v, [25, 75])
    print(f"{name}: {np.median(v):.2f} ms (IQR {q3 - q1:.2f} ms, min {v.min():.2f}, n={len(v)})")
    print(f"{name}_floor: {floor_s * 1e3:.2f} ms (weights read once per pass at the measured bandwidth"
          + (f"; {gflop:.4g} GFLOP" if gflop is not None else "") + ")")
    print(f"{name}_over_floor: {np.median(v) / 1e3 / floor_s:.2f} x")


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="pi05", help="pi05 (the point of it) | small | tiny (a check on a CPU)")
    ap.add_argument("--profile", default="libero", choices=("libero", "dual_arm"))
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--dtype", default="bf16", choices=list(DTYPES))
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10, help="the expert's Euler steps")
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"bench/gpu.py: no CUDA device here (torch {torch.__version__}, CUDA build "
                         f"{torch.version.cuda or 'none'}, torch.cuda.is_available() is False). It measures the pi05 "
                         "shapes on a GPU; on this machine run its logic with --device cpu --config tiny.")
    dtype = DTYPES[a.dtype]
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    bw = bandwidth(dev, 1024 if dev.type == "cuda" else 64)
    print(f"device: {name}; torch {torch.__version__}; {a.config} ({a.profile}), {a.dtype}")
    print(f"memory_bandwidth: {bw / 1e9:.0f} GB/s (device-to-device copy, measured)")
    model = build(a.config, a.profile, dev, dtype)
    planner = Planner(model, device=dev)
    ex = Executor.sharing(planner, steps=a.steps, seed=0)
    p, cfg = model.profile, model.cfg
    rng = np.random.default_rng(0)
    lim = p.limits() if a.profile == "dual_arm" else None
    state = (lim.position_lo + lim.position_hi) / 2 if lim is not None else np.zeros(p.action_dim)
    obs = Observation({c: rng.integers(0, 255, (cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
                       for c in cfg.cameras}, state, "pick up the black bowl and place it on the plate")
    wp = Waypoint(state[: p.n_config] + 0.05, np.zeros(p.n_gripper, dtype=bool), 12)
    pm = model.planner
    with torch.inference_mode():
        x = pm.prepare([planner._observation(obs, None)])
        x = type(x)(**{k: getattr(x, k).to(dev) for k in x.__dataclass_fields__})
        prefix = ex.prefix(obs)
        passes = {d: pm.decode(x, d, allow_end=False).passes for d in ("block_ar", "token_ar")}
        calls = {
            "plan_block_ar": lambda: pm.decode(x, "block_ar", allow_end=False),
            "plan_token_ar": lambda: pm.decode(x, "token_ar", allow_end=False),
            "expert_segment": lambda: ex.actions(obs, None, state, wp),
            "expert_denoise": lambda: ex.actions(obs, None, state, wp, prefix=prefix),
        }
        t = _floor.interleaved(calls, a.repeats, a.warmup, sync)
    b = pass_bytes(model)
    P = prefix.cache.pad.shape[1]
    floors = {
        "plan_block_ar": (b["prefill"] + (passes["block_ar"] - 1) * b["pass_block_ar"]) / bw,
        "plan_token_ar": (b["prefill"] + (passes["token_ar"] - 1) * b["pass_token_ar"]) / bw,
        "expert_segment": (b["prefill"] + b["expert_segment_once"] + a.steps * b["expert_step"]) / bw,
        "expert_denoise": (b["expert_segment_once"] + a.steps * b["expert_step"]) / bw,
    }
    L, M = pm.L, pm.M
    size = {f: len(getattr(pm, f"head_{f}")) for f in pm.readout}
    gflop = {
        "plan_block_ar": _floor.flops(_floor.block_ar_plan(cfg, P, L, M, [(len(i), size[f]) for f, i in
                                                                          pm.readout.items()])) / 1e9,
        "expert_segment": _floor.flops(_floor.prefill(cfg, P) + _floor.expert_denoise(cfg, P, a.steps)) / 1e9,
        "expert_denoise": _floor.flops(_floor.expert_denoise(cfg, P, a.steps)) / 1e9,
    }
    print(f"prefix_tokens: {P}")
    print(f"weights_read_per_block_ar_pass: {b['pass_block_ar'] / 2**20:.1f} MiB; prefill {b['prefill'] / 2**20:.1f} "
          f"MiB; expert step {b['expert_step'] / 2**20:.1f} MiB")
    print(f"passes_block_ar: {passes['block_ar']} passes")
    print(f"passes_token_ar: {passes['token_ar']} passes")
    for k in ("expert_denoise", "expert_segment", "plan_token_ar", "plan_block_ar"):
        line(f"{k}_{a.config}", t[k], floors[k], gflop.get(k))
    ratio = float(np.median(t["plan_token_ar"]) / np.median(t["plan_block_ar"]))
    print(f"latency_ratio_token_ar_over_block_ar_{a.config}: {ratio:.1f} x")
    return {k: float(np.median(v)) for k, v in t.items()} | {f"{k}_floor": v for k, v in floors.items()}


if __name__ == "__main__":
    main()
