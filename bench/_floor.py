"""The arithmetic floor of a model call: its matrix products alone, at the speed this machine runs them now.

A call's GEMMs are listed from the config (``Gemm``: M x K @ K x N, ``count`` times: the projections, attention's
QK^T and PV per KV-head group, the LM-head rows, the vision tower's patch embedding and layers, the expert's
input/output projections and per-segment condition MLPs). ``Floor`` allocates their operands once and runs exactly
those products back to back with ``torch.matmul`` (the layout the inference path uses); its time, measured
interleaved with the real call in the same run (same load, same moment), is the floor: the FLOPs divided by the
GEMM throughput of those shapes. A latency divided by it (``*_over_floor``) reads the same on any machine:
1.0 would be a call that does nothing but its matrix products.

Elementwise ops, softmax, norms and Python are what a call costs above its floor. Each ``torch.matmul`` of the floor
pays one dispatch too (a few us on a CPU), as every product of the real call does.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from wayvla_core.models.configs import VisionConfig, WayvlaConfig
from wayvla_core.models.gemma import GemmaConfig
from wayvla_core.profiles import get_profile


@dataclass(frozen=True)
class Gemm:
    m: int
    k: int
    n: int
    count: int = 1

    @property
    def flops(self) -> int:
        return 2 * self.m * self.k * self.n * self.count


def gemma_pass(c: GemmaConfig, n: int, keys: int, batch: int = 1) -> list[Gemm]:
    """One pass of a Gemma stack over n new tokens attending to ``keys`` keys (the inference path's fused q|k|v and
    gate|up products; attention batched per KV head: its query heads' rows together)."""
    rows, g = batch * n, c.num_heads // c.num_kv_heads
    per_layer = [
        Gemm(rows, c.width, (c.num_heads + 2 * c.num_kv_heads) * c.head_dim),  # q|k|v
        Gemm(g * n, c.head_dim, keys, batch * c.num_kv_heads),  # QK^T
        Gemm(g * n, keys, c.head_dim, batch * c.num_kv_heads),  # PV
        Gemm(rows, c.num_heads * c.head_dim, c.width),  # o
        Gemm(rows, c.width, 2 * c.mlp_dim),  # gate|up
        Gemm(rows, c.mlp_dim, c.width),  # down
    ]
    return [Gemm(x.m, x.k, x.n, x.count * c.depth) for x in per_layer]


def conv_vision(v: VisionConfig, out_width: int, images: int) -> list[Gemm]:
    """The conv encoder (``conv_vision.ConvEncoder``) as im2col products: each 3x3 conv is (output pixels) x
    (9 * in channels) @ (9 * in channels) x (out channels); then the projector."""
    out, cin, side = [], 5, v.image_size
    for cout in v.channels:
        side = (side + 1) // 2
        out += [Gemm(images * side * side, 9 * cin, cout), Gemm(images * side * side, 9 * cout, cout)]
        cin = cout
    return out + [Gemm(images * v.num_tokens, v.width, out_width)]


def vision(v: VisionConfig, out_width: int, images: int) -> list[Gemm]:
    """The SigLIP tower (or the conv encoder) and projector over ``images`` images."""
    if v.kind == "conv":
        return conv_vision(v, out_width, images)
    t = images * v.grid**2
    hd = v.width // v.num_heads
    out = [Gemm(t, 3 * v.patch_size**2, v.width)]  # patch embedding
    per_layer = [Gemm(t, v.width, v.width, 3), Gemm(v.grid**2, hd, v.grid**2, images * v.num_heads),
                 Gemm(v.grid**2, v.grid**2, hd, images * v.num_heads), Gemm(t, v.width, v.width),
                 Gemm(t, v.width, v.mlp_dim), Gemm(t, v.mlp_dim, v.width)]
    out += [Gemm(x.m, x.k, x.n, x.count * v.depth) for x in per_layer]
    return out + [Gemm(images * v.num_tokens, v.width, out_width)]


def prefill(cfg: WayvlaConfig, prefix_len: int, batch: int = 1) -> list[Gemm]:
    return vision(cfg.vision, cfg.backbone.width, batch * len(cfg.cameras)) + \
        gemma_pass(cfg.backbone, prefix_len, prefix_len, batch)


def head(cfg: WayvlaConfig, rows: int, family_sizes: Sequence[int]) -> list[Gemm]:
    """Slot-constrained LM-head calls: ``rows`` rows against each family's ids."""
    return [Gemm(rows, cfg.backbone.width, f) for f in family_sizes]


def token_ar_plan(cfg: WayvlaConfig, prefix_len: int, passes: list[int], family_of_pass: list[int]) -> list[Gemm]:
    """Prefill + one pass per value token: ``passes`` are the tokens fed to each pass (1 or 2)."""
    out, keys = prefill(cfg, prefix_len), prefix_len
    for n, f in zip(passes, family_of_pass, strict=True):
        keys += n
        out += gemma_pass(cfg.backbone, n, keys) + head(cfg, 1, [f])
    return out


def block_ar_plan(cfg: WayvlaConfig, prefix_len: int, block_len: int, blocks: int,
                  readout: Sequence[tuple[int, int]]) -> list[Gemm]:
    """Prefill + one pass per block; ``readout`` (rows, family size) per LM-head call of a block."""
    out = prefill(cfg, prefix_len)
    for k in range(blocks):
        out += gemma_pass(cfg.backbone, block_len, prefix_len + (k + 1) * block_len)
        out += [Gemm(r, cfg.backbone.width, f) for r, f in readout]
    return out


def expert_denoise(cfg: WayvlaConfig, prefix_len: int, steps: int, batch: int = 1) -> list[Gemm]:
    """The expert's Euler steps over a cached prefix: per segment the condition MLP and AdaRMS modulation of all
    steps, per step the suffix pass (4 + D tokens) and the action input/output projections."""
    e, A, S = cfg.expert, get_profile(cfg.profile).action_dim, 4 + cfg.action_horizon
    w, rows = e.width, steps * batch
    n_norms = 2 * e.depth + 1
    out = [Gemm(rows, w, w, 2), Gemm(rows, w, 3 * w * n_norms)]  # time MLP, every norm's (scale, shift, gate)
    step = gemma_pass(e, S, prefix_len + S, batch) + [Gemm(batch * cfg.action_horizon, A, w),
                                                       Gemm(batch * cfg.action_horizon, w, A)]
    return out + [Gemm(x.m, x.k, x.n, x.count * steps) for x in step]


def flops(gemms: Sequence[Gemm]) -> int:
    return sum(g.flops for g in gemms)


class Floor:
    """The GEMMs of a call, ready to run back to back (operands allocated once, random normal)."""

    def __init__(self, gemms: Sequence[Gemm], dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"):
        self.gemms = list(gemms)
        self.flops = flops(self.gemms)
        shapes = {(g.m, g.k, g.n) for g in self.gemms}
        gen = torch.Generator(device="cpu").manual_seed(0)
        self.ops = {s: (torch.randn(s[0], s[1], generator=gen).to(device, dtype),
                        torch.randn(s[1], s[2], generator=gen).to(device, dtype)) for s in shapes}
        self.device = torch.device(device)

    def run(self) -> None:
        for g in self.gemms:
            a, b = self.ops[(g.m, g.k, g.n)]
            for _ in range(g.count):
                torch.matmul(a, b)
        if self.device.type == "cuda":
            torch.cuda.synchronize()


def interleaved(calls: dict[str, Callable[[], object]], repeats: int, warmup: int = 2,
                sync: Callable[[], None] = lambda: None) -> dict[str, list[float]]:
    """Wall seconds of each call, ``repeats`` rounds, the calls interleaved in alternating order (same load)."""
    names = list(calls)
    out: dict[str, list[float]] = {k: [] for k in names}
    for r in range(warmup + repeats):
        for k in names if r % 2 == 0 else names[::-1]:
            sync()
            t0 = time.perf_counter()
            calls[k]()
            sync()
            if r >= warmup:
                out[k].append(time.perf_counter() - t0)
    return out


def report(tag: str, latency_s: Sequence[float], floor_s: Sequence[float], floor_flops: int) -> float:
    """Print ``{tag}_floor`` and ``{tag}_over_floor`` lines (medians, with the floor's GFLOP and GFLOP/s; where the
    call and its floor ran in the same rounds, the spread of the rounds' own ratios: a shared machine's noise);
    -> the ratio."""
    lat, fl = float(np.median(latency_s)), float(np.median(floor_s))
    q1, q3 = np.percentile(floor_s, [25, 75])
    print(f"{tag}_floor: {fl * 1e3:.3f} ms ({floor_flops / 1e9:.4f} GFLOP at {floor_flops / fl / 1e9:.1f} GFLOP/s "
          f"measured for these shapes; IQR {(q3 - q1) * 1e3:.3f} ms)")
    ratio = lat / fl
    spread = ""
    if len(latency_s) == len(floor_s) and len(latency_s) >= 5:  # measured round by round: each round's own ratio
        r = np.asarray(latency_s) / np.asarray(floor_s)
        spread = f" (round by round: median {np.median(r):.2f}, p10..p90 {np.percentile(r, 10):.2f}.." \
                 f"{np.percentile(r, 90):.2f})"
    print(f"{tag}_over_floor: {ratio:.2f} x{spread}")
    return ratio
