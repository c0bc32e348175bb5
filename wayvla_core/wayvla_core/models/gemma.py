"""A Gemma-style decoder (the PaliGemma language model and the pi0.5 action expert are both this).

RMSNorm with Gemma's (1 + w) scale, rotary position embedding (half-split, as big_vision / HF Gemma),
multi-query / grouped-query attention via ``num_kv_heads``, GeGLU MLP (tanh GELU), pre-norm residual blocks,
a final norm and an LM head tied to the embedding. Attention always takes an explicit boolean mask
([B, T_query, T_key], True = may attend; see ``masks.py``) and an optional per-layer KV cache.

Embedding scale convention: ``Gemma.embed(ids)`` returns ``table[ids] * sqrt(width)`` (Gemma's normalizer);
``Gemma.forward`` takes embeddings and does *not* scale them, so image tokens from the vision projector enter
unscaled (the PaliGemma convention: HF divides image features by sqrt(width) before its model multiplies every
input by it; openpi scales only the language embeddings).

Two ways through the same weights:
- ``Gemma.forward`` / ``Block.forward``: the training and reference path (autograd, any mask, a KV cache passed
  as a list and returned grown by one ``torch.cat`` per layer). RoPE tables are computed once per pass and shared
  by every layer and by q and k.
- The inference path (``FastStack``, ``KVCache``, ``rope_tables``): no autograd, a preallocated KV cache written
  in place, RoPE tables and the additive attention bias built once per pass by the caller, q|k|v and gate|up
  projections fused into pre-transposed *derived* matrices (built from the stored parameters, which keep their
  HF / openpi / LeRobot names and shapes; rebuilt when a parameter changes), the (1 + w) norm scales folded in
  once. ``tests/core/planner/test_fast_paths.py`` checks it against the reference.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from wayvla_core.models.compiled import PrefixKV

KV = tuple[torch.Tensor, torch.Tensor]  # (k, v), each [B, num_kv_heads, T, head_dim]


@dataclass(frozen=True)
class GemmaConfig:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    vocab_size: int
    rope_base: float = 10000.0
    norm_eps: float = 1e-6

    def __post_init__(self) -> None:
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads ({self.num_heads}) must be a multiple of num_kv_heads ({self.num_kv_heads})")
        if self.head_dim % 2:
            raise ValueError(f"head_dim must be even for rotary embeddings, got {self.head_dim}")


class RMSNorm(nn.Module):
    """x / rms(x) * (1 + w), computed in float32; w starts at zero."""

    def __init__(self, width: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(width))

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        xf = x if x.dtype == torch.float32 else x.float()
        return xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight if self.weight.dtype == torch.float32 else self.weight.float()
        y = self._normalize(x) * (1.0 + w)
        return y if y.dtype == x.dtype else y.to(x.dtype)


class AdaRMSNorm(nn.Module):
    """Adaptive RMSNorm (pi0.5 expert): a condition c -> (scale, shift, gate) through one linear layer.

    y = rms_norm(x) * (1 + scale) + shift, and the block multiplies its residual branch by ``gate``.
    The linear layer is zero-initialized, so at init y equals the unconditioned RMSNorm (w = 0) and the
    gate equals ``gate_offset``: 1.0 (default) makes the gated residual a plain residual at init; openpi's
    checkpoints use ``x + y * gate`` with no offset, so load those with ``gate_offset=0.0``.
    """

    def __init__(self, width: int, cond_dim: int, eps: float = 1e-6, gate_offset: float = 1.0):
        super().__init__()
        self.eps = eps
        self.gate_offset = gate_offset
        self.dense = nn.Linear(cond_dim, 3 * width)
        nn.init.zeros_(self.dense.weight)
        nn.init.zeros_(self.dense.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, T, W], cond [B, cond_dim] or [B, T, cond_dim] -> (y [B, T, W], gate [B, 1 or T, W])."""
        if cond.dim() == 2:
            cond = cond[:, None, :]
        scale, shift, gate = self.dense(cond).chunk(3, dim=-1)
        f32 = x.dtype == torch.float32 and scale.dtype == torch.float32
        xf = x if f32 else x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        y = y * (1.0 + scale) + shift if f32 else y * (1.0 + scale.float()) + shift.float()
        gate = gate + self.gate_offset
        return (y, gate) if f32 else (y.to(x.dtype), gate.to(x.dtype))


Rope = tuple[torch.Tensor, torch.Tensor]  # (cos, sin), each [B, 1, T, head_dim / 2] float32


def rope_tables(positions: torch.Tensor, head_dim: int, base: float) -> Rope:
    """cos/sin of the rotary angles of ``positions`` [B, T] (int): computed once per pass, shared by every layer
    and by q and k. -> (cos, sin), each [B, 1, T, head_dim / 2] float32."""
    d = head_dim // 2
    inv = base ** (-torch.arange(d, device=positions.device, dtype=torch.float32) / d)  # [D/2]
    ang = positions.float()[:, None, :, None] * inv  # [B, 1, T, D/2]
    return ang.cos(), ang.sin()


def apply_rope(x: torch.Tensor, cs: Rope) -> torch.Tensor:
    """Rotary embedding, half-split layout (big_vision / HF Gemma). x [B, H, T, D] with tables of ``rope_tables``."""
    cos, sin = cs
    d = x.shape[-1] // 2
    xf = x if x.dtype == torch.float32 else x.float()
    x1, x2 = xf[..., :d], xf[..., d:]
    out = torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)
    return out if out.dtype == x.dtype else out.to(x.dtype)


def rope(x: torch.Tensor, positions: torch.Tensor, base: float) -> torch.Tensor:
    """Rotary embedding, half-split layout. x [B, H, T, D], positions [B, T] (int) -> same shape as x."""
    return apply_rope(x, rope_tables(positions, x.shape[-1], base))


class Attention(nn.Module):
    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.cfg = cfg
        h, kvh, hd, w = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, cfg.width
        self.q_proj = nn.Linear(w, h * hd, bias=False)
        self.k_proj = nn.Linear(w, kvh * hd, bias=False)
        self.v_proj = nn.Linear(w, kvh * hd, bias=False)
        self.o_proj = nn.Linear(h * hd, w, bias=False)

    def forward(
        self, x: torch.Tensor, positions: torch.Tensor | Rope, mask: torch.Tensor, past_kv: KV | None = None
    ) -> tuple[torch.Tensor, KV]:
        """x [B, T, W], positions [B, T] (or their ``rope_tables``), mask [B, T, T_past + T] bool
        -> (out [B, T, W], (k, v) of the past and the T new tokens: the grown cache).

        ``past_kv`` (k, v) are concatenated *before* the new keys, so mask columns are [past..., new...].
        """
        c = self.cfg
        B, T, _ = x.shape
        cs = positions if isinstance(positions, tuple) else rope_tables(positions, c.head_dim, c.rope_base)
        q = self.q_proj(x).view(B, T, c.num_heads, c.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(B, T, c.num_kv_heads, c.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(B, T, c.num_kv_heads, c.head_dim).transpose(1, 2)
        q, k = apply_rope(q, cs), apply_rope(k, cs)
        if past_kv is not None:
            k_all, v_all = torch.cat([past_kv[0], k], dim=2), torch.cat([past_kv[1], v], dim=2)
        else:
            k_all, v_all = k, v
        if mask.shape != (B, T, k_all.shape[2]):
            want = (B, T, k_all.shape[2])
            raise ValueError(f"attention mask must be {want} (batch, queries, keys), got {tuple(mask.shape)}")
        out = F.scaled_dot_product_attention(
            q, k_all, v_all, attn_mask=mask[:, None], scale=c.head_dim**-0.5, enable_gqa=c.num_heads != c.num_kv_heads
        )
        return self.o_proj(out.transpose(1, 2).reshape(B, T, c.num_heads * c.head_dim)), (k_all, v_all)


class MLP(nn.Module):
    """GeGLU: down(gelu_tanh(gate(x)) * up(x))."""

    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class Block(nn.Module):
    """Pre-norm attention + GeGLU MLP. With ``cond_dim`` the norms are AdaRMS and the residuals gated."""

    def __init__(self, cfg: GemmaConfig, cond_dim: int | None = None):
        super().__init__()
        self.cond_dim = cond_dim
        if cond_dim is None:
            self.input_layernorm: nn.Module = RMSNorm(cfg.width, cfg.norm_eps)
            self.post_attention_layernorm: nn.Module = RMSNorm(cfg.width, cfg.norm_eps)
        else:
            self.input_layernorm = AdaRMSNorm(cfg.width, cond_dim, cfg.norm_eps)
            self.post_attention_layernorm = AdaRMSNorm(cfg.width, cond_dim, cfg.norm_eps)
        self.self_attn = Attention(cfg)
        self.mlp = MLP(cfg.width, cfg.mlp_dim)

    def _norm(
        self, norm: nn.Module, x: torch.Tensor, cond: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.cond_dim is None:
            return norm(x), None
        if cond is None:
            raise ValueError("this block has AdaRMS norms (cond_dim set) and needs `cond`")
        return norm(x, cond)

    def forward(
        self,
        x: torch.Tensor,
        positions: torch.Tensor | Rope,
        mask: torch.Tensor,
        past_kv: KV | None = None,
        cond: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, KV]:
        """-> (x, (k, v) of the past and the new tokens). ``positions`` [B, T] or their ``rope_tables``."""
        h, gate = self._norm(self.input_layernorm, x, cond)
        a, kv = self.self_attn(h, positions, mask, past_kv)
        x = x + (a if gate is None else a * gate)
        h, gate = self._norm(self.post_attention_layernorm, x, cond)
        m = self.mlp(h)
        return x + (m if gate is None else m * gate), kv


class Gemma(nn.Module):
    """Embedding (x sqrt(width) in ``embed``), blocks, final norm, tied LM head."""

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.width)
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = RMSNorm(cfg.width, cfg.norm_eps)
        init_weights(self)

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        """ids [B, T] -> [B, T, W], scaled by sqrt(width) like Gemma's text embeddings."""
        e = self.embed_tokens(ids)
        return e * torch.tensor(math.sqrt(self.cfg.width), dtype=e.dtype)

    def forward(
        self,
        embeds: torch.Tensor,
        positions: torch.Tensor | Rope,
        mask: torch.Tensor | None,
        kv_cache: list[KV] | None = None,
        *,
        cache: KVCache | None = None,
        start: int = 0,
        stack: FastStack | None = None,
    ) -> tuple[torch.Tensor, list[KV] | KVCache]:
        """embeds [B, T, W] (already scaled), positions [B, T], mask [B, T, T_cache + T].

        Returns (hidden [B, T, W] after the final norm, new cache): per layer (k, v) covering the cached tokens
        followed by the T new ones, ready to pass back as ``kv_cache`` for the next pass.

        With ``cache`` (a ``KVCache``; inference only) the pass runs the inference path over cache positions
        [start, start + T), writing their K/V in place: then ``positions`` is ``rope_tables_full`` of the T
        positions, ``mask`` the additive bias [B, 1, T, start + T] (None = attend to all) and ``stack`` the
        ``fast()`` weights if the caller holds them; it returns (hidden after the final norm, ``cache``).
        """
        if cache is not None:
            x = (stack or self.fast()).run(embeds, positions, mask, cache, start)
            return self.final_norm(x), cache
        if kv_cache is not None and len(kv_cache) != len(self.layers):
            raise ValueError(f"kv_cache has {len(kv_cache)} layers, the model has {len(self.layers)}")
        x = embeds
        cs = rope_tables(positions, self.cfg.head_dim, self.cfg.rope_base)  # once per pass, for every layer
        new_cache: list[KV] = []
        for i, layer in enumerate(self.layers):
            x, kv = layer(x, cs, mask, kv_cache[i] if kv_cache is not None else None)
            new_cache.append(kv)
        return self.norm(x), new_cache

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Tied LM head: hidden [..., W] -> [..., vocab]."""
        return hidden @ self.embed_tokens.weight.T

    # --- inference path (no autograd; see FastStack) -------------------------------------------------------------
    def fast(self) -> FastStack:
        """The derived inference weights of the layers (cached; rebuilt when a parameter changes)."""
        return FastStack.of(self, self.layers)

    def new_cache(self, batch: int, capacity: int, zero: bool = False) -> KVCache:
        c, w = self.cfg, self.embed_tokens.weight
        return KVCache(c.depth, batch, c.num_kv_heads, capacity, c.head_dim, w.dtype, w.device, zero)

    def final_norm(self, x: torch.Tensor) -> torch.Tensor:
        """The final RMSNorm of ``forward`` (on any subset of rows, e.g. only the last token's)."""
        return rms(x, 1.0 + self.norm.weight, self.norm.eps)



def init_weights(root: nn.Module) -> None:
    """Normal(0.02) linear layers, zero biases, 1/sqrt(width) embeddings; AdaRMS modulation stays zero."""
    for m in root.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            # With the sqrt(width) input scale this gives unit-variance inputs and modest tied logits.
            nn.init.normal_(m.weight, std=m.embedding_dim**-0.5)
    for m in root.modules():
        if isinstance(m, AdaRMSNorm):
            nn.init.zeros_(m.dense.weight)
            nn.init.zeros_(m.dense.bias)


# --- inference path ----------------------------------------------------------------------------------------------
# Everything below runs under no_grad / inference_mode only. It computes the same network as ``Block.forward`` from
# derived copies of the weights (``FastStack``); the stored parameters are only read.

NEG_INF = float("-inf")


def attention_bias(mask: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Boolean mask [B, Tq, Tk] (True = may attend) -> additive bias [B, 1, Tq, Tk] (0 / -inf), built once per pass."""
    return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(~mask, NEG_INF)[:, None]


PAD_KEYED_ENTRIES = 8


def pad_keyed(owner: nn.Module, attr: str, pad: torch.Tensor, key: tuple, make: Callable[[], Any]) -> Any:
    """``make()`` (tensors that follow from a padding mask's values alone: attention biases, RoPE tables), kept on
    ``owner`` for the last ``PAD_KEYED_ENTRIES`` masks seen: a node's segments share one instruction, so one prefix
    layout, and each build is a dozen small ops. Built as plain tensors (whatever the caller's mode); callers never
    write to them. A CUDA mask builds anew each call (reading its values would wait for the device)."""
    if pad.device.type != "cpu":
        return make()
    cache: OrderedDict = owner.__dict__.setdefault(attr, OrderedDict())  # a plain attribute: not in the state dict
    full = (key, tuple(pad.shape), pad.numpy().tobytes())
    hit = cache.get(full)
    if hit is None:
        with torch.inference_mode(False), torch.no_grad():
            hit = cache[full] = make()
        while len(cache) > PAD_KEYED_ENTRIES:
            cache.popitem(last=False)
    else:
        cache.move_to_end(full)
    return hit


def rope_tables_full(positions: torch.Tensor, head_dim: int, base: float) -> Rope:
    """The tables of ``rope_tables`` in the layout of the inference path: (cos|cos, -sin|sin), each
    [B, T, 1, head_dim] float32, so that rope(x) = x * c + swap_halves(x) * s for x [B, T, heads, head_dim]."""
    cos, sin = rope_tables(positions, head_dim, base)  # [B, 1, T, D/2]
    cos, sin = cos[:, 0, :, None], sin[:, 0, :, None]  # [B, T, 1, D/2]
    return torch.cat([cos, cos], -1), torch.cat([-sin, sin], -1)


def grouped_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None,
                      scale: float) -> torch.Tensor:
    """softmax(q kᵀ scale + bias) v of q [B, H, T, hd] over k, v [B, KVH, K, hd] (bias [B, 1, T, K]): SDPA with
    ``enable_gqa``, written out for export. Each K/V head's G = H / KVH query heads are one [G T, hd] matrix, so K and V
    are never expanded to H heads: an exported graph of it has half the nodes of SDPA's decomposition (which builds
    the expanded K/V through runtime shape arithmetic)."""
    B, H, T, hd = q.shape
    kvh = k.shape[1]
    s = torch.matmul(q.reshape(B, kvh, (H // kvh) * T, hd), k.transpose(-1, -2)) * scale  # [B, KVH, G T, K]
    s = s.view(B, H, T, -1)
    if bias is not None:
        s = s + bias
    p = torch.softmax(s, -1, dtype=torch.float32).to(q.dtype).view(B, kvh, (H // kvh) * T, -1)
    return torch.matmul(p, v).view(B, H, T, hd)


def rms(x: torch.Tensor, weight: torch.Tensor | None, eps: float) -> torch.Tensor:
    """x / rms(x) (* weight): ``RMSNorm._normalize``'s formula, op for op (``F.rms_norm`` on a CPU decomposes into
    more ops, with float32 copies)."""
    if x.dtype == torch.float32 and torch.compiler.is_exporting():  # ONNX Runtime fuses this form into one node
        w = torch.ones(x.shape[-1], dtype=x.dtype, device=x.device) if weight is None else weight
        return x / torch.sqrt(torch.mean(x.pow(2), -1, keepdim=True) + eps) * w  # (SimplifiedLayerNormalization)
    y = x * torch.rsqrt(torch.mean(x * x, -1, keepdim=True) + eps)
    return y if weight is None else y * weight


def _rope_full(x: torch.Tensor, cs: Rope) -> torch.Tensor:
    """x [B, T, heads, D] -> roped (the half-split rotation of ``apply_rope``) with ``rope_tables_full`` tables."""
    d = x.shape[-1] // 2
    xf = x if x.dtype == torch.float32 else x.float()
    out = torch.addcmul(xf * cs[0], torch.cat([xf[..., d:], xf[..., :d]], -1), cs[1])
    return out if out.dtype == x.dtype else out.to(x.dtype)


class KVCache:
    """Preallocated K/V of every layer, each [B, num_kv_heads, capacity, head_dim], written in place.

    ``layer(i, end)`` is layer i's (k, v) view of positions [0, end): the ``KV`` the reference path and the expert
    read. One allocation per decode or segment (a plan's prefix views stay valid for the expert afterwards)."""

    def __init__(self, depth: int, batch: int, kv_heads: int, capacity: int, head_dim: int,
                 dtype: torch.dtype, device: torch.device | str, zero: bool = False):
        alloc = torch.zeros if zero else torch.empty
        self.k = alloc(depth, batch, kv_heads, capacity, head_dim, dtype=dtype, device=device)
        self.v = alloc(depth, batch, kv_heads, capacity, head_dim, dtype=dtype, device=device)
        self.ks, self.vs = list(self.k.unbind(0)), list(self.v.unbind(0))
        self.capacity = capacity

    def layer(self, i: int, end: int) -> KV:
        return self.ks[i][:, :, :end], self.vs[i][:, :, :end]

    def layers(self, end: int) -> list[KV]:
        return [self.layer(i, end) for i in range(len(self.ks))]

    def put(self, kv: Sequence[KV], start: int = 0) -> int:
        """Copy per-layer (k, v) [B, KVH, T, hd] in at [start, start + T); -> start + T."""
        n = kv[0][0].shape[2]
        for i, (k, v) in enumerate(kv):
            self.ks[i].narrow(2, start, n).copy_(k)
            self.vs[i].narrow(2, start, n).copy_(v)
        return start + n


@dataclass
class FastBlock:
    """Derived inference weights of one ``Block``: fused and pre-transposed ([in, out]) where ``fused``, else views of
    the stored matrices (large models: no second copy of the weights)."""

    q: torch.Tensor | None  # [W, H hd]            (unfused)
    k: torch.Tensor | None  # [W, KVH hd]
    v: torch.Tensor | None  # [W, KVH hd]
    qkv: torch.Tensor | None  # [W, (H + 2 KVH) hd] (fused)
    o: torch.Tensor  # [H hd, W]
    gate: torch.Tensor | None  # [W, mlp]
    up: torch.Tensor | None
    gu: torch.Tensor | None  # [W, 2 mlp]          (fused)
    down: torch.Tensor  # [mlp, W]
    norm1: torch.Tensor | None  # 1 + w of the input RMSNorm (None: AdaRMS, modulated per call)
    norm2: torch.Tensor | None
    eps1: float
    eps2: float


FUSE_MAX_PARAMS = 200_000_000  # above this a stack keeps using its stored matrices (no derived copy in memory)


def _t(w: torch.Tensor, copy: bool) -> torch.Tensor:
    """[out, in] -> [in, out]: a contiguous copy, or a view of the stored matrix."""
    w = w.detach().t()
    return w.contiguous() if copy else w


def _one_plus(norm: nn.Module) -> torch.Tensor:
    """RMSNorm's (1 + w) scale, computed once (in float32, like ``RMSNorm.forward``)."""
    return (1.0 + norm.weight.float()).to(norm.weight.dtype).detach().clone()


def params_of(modules: Sequence[nn.Module]) -> list[nn.Parameter]:
    """Every parameter of ``modules`` in ``parameters()``'s order (pre-order, each once): a plain walk of the
    modules' dicts, a quarter of ``parameters()``'s cost, which the signature checks below pay on every call."""
    out: list[nn.Parameter] = []
    seen: set[int] = set()

    def walk(m: nn.Module) -> None:
        for q in m._parameters.values():
            if q is not None and id(q) not in seen:
                seen.add(id(q))
                out.append(q)
        for c in m._modules.values():
            if c is not None:
                walk(c)

    for m in modules:
        walk(m)
    return out


def _signature(params: Sequence[torch.Tensor]) -> tuple:
    # inference tensors (a model built under inference_mode) have no version counter: their storage decides
    return tuple((p.data_ptr(), -1 if p.is_inference() else p._version, p.dtype, p.device) for p in params)


class FastStack:
    """Derived inference weights of a stack of ``Block``s (the backbone's layers, or the expert's blocks).

    ``FastStack.of(module, blocks)`` returns the one cached on ``module``, rebuilt when any parameter of the blocks
    changed since (its storage, version counter, dtype or device: an optimizer step, ``load_state_dict``, ``.to``).
    The stored parameters keep their names and shapes, so every checkpoint layout loads as before."""

    def __init__(self, blocks: Sequence[Block], fuse: bool | None = None):
        params = params_of(blocks)
        self.signature = _signature(params)
        if fuse is None:
            fuse = sum(p.numel() for p in params) <= FUSE_MAX_PARAMS
        self.fused = fuse
        cfg = blocks[0].self_attn.cfg
        self.cfg = cfg
        self.blocks: list[FastBlock] = []
        # plain tensors (not inference tensors, no autograd), whatever mode the caller is in
        with torch.inference_mode(False), torch.no_grad():
            for b in blocks:
                a, m = b.self_attn, b.mlp
                wq, wk, wv = a.q_proj.weight.detach(), a.k_proj.weight.detach(), a.v_proj.weight.detach()
                plain = b.cond_dim is None
                self.blocks.append(FastBlock(
                    q=None if fuse else wq.t(), k=None if fuse else wk.t(), v=None if fuse else wv.t(),
                    qkv=torch.cat([wq, wk, wv]).t().contiguous() if fuse else None,
                    o=_t(a.o_proj.weight, fuse),
                    gate=None if fuse else _t(m.gate_proj.weight, False),
                    up=None if fuse else _t(m.up_proj.weight, False),
                    gu=torch.cat([m.gate_proj.weight, m.up_proj.weight]).detach().t().contiguous() if fuse else None,
                    down=_t(m.down_proj.weight, fuse),
                    norm1=_one_plus(b.input_layernorm) if plain else None,
                    norm2=_one_plus(b.post_attention_layernorm) if plain else None,
                    eps1=b.input_layernorm.eps, eps2=b.post_attention_layernorm.eps,
                ))

    def nbytes(self) -> int:
        """Bytes of the weights a pass reads (what an exported graph of this stack holds)."""
        return sum(t.numel() * t.element_size() for b in self.blocks for t in vars(b).values()
                   if isinstance(t, torch.Tensor))

    def baked(self) -> list:
        """What an exported graph of this stack holds (``compiled.Exported``'s on-disk cache key): its config, whether
        fused, every derived weight."""
        return [repr(self.cfg), self.fused, *(v for b in self.blocks for v in vars(b).values())]

    @classmethod
    def of(cls, owner: nn.Module, blocks: Sequence[Block], attr: str = "_fast_stack") -> FastStack:
        cached = owner.__dict__.get(attr)
        if cached is None or cached.signature != _signature(params_of(blocks)):
            cached = cls(blocks)
            owner.__dict__[attr] = cached  # a plain attribute: never in the state dict, never moved by .to()
        return cached

    # --- one block -------------------------------------------------------------------------------------------
    def _qkv(self, b: FastBlock, a: torch.Tensor, cs: Rope) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> roped q [B, H, T, hd], roped k and v [B, KVH, T, hd] (views)."""
        c = self.cfg
        B, T, _ = a.shape
        H, KVH, hd = c.num_heads, c.num_kv_heads, c.head_dim
        if b.qkv is not None:
            y = torch.matmul(a, b.qkv).view(B, T, H + 2 * KVH, hd)
            qk = _rope_full(y[:, :, : H + KVH], cs)  # q and k roped together, one table
            return qk[:, :, :H].transpose(1, 2), qk[:, :, H:].transpose(1, 2), y[:, :, H + KVH:].transpose(1, 2)
        q = _rope_full(torch.matmul(a, b.q).view(B, T, H, hd), cs)
        k = _rope_full(torch.matmul(a, b.k).view(B, T, KVH, hd), cs)
        return q.transpose(1, 2), k.transpose(1, 2), torch.matmul(a, b.v).view(B, T, KVH, hd).transpose(1, 2)

    def _attend(self, b: FastBlock, i: int, a: torch.Tensor, cs: Rope, bias: torch.Tensor | None,
                cache: KVCache | PrefixKV, start: int) -> torch.Tensor:
        """Attention of the T new tokens over cache positions [0, start + T) (their K/V written at start); over a
        ``PrefixKV``, over the prefix and themselves (concatenated: nothing written, ``start`` unused)."""
        c = self.cfg
        B, T, _ = a.shape
        q, k, v = self._qkv(b, a, cs)
        if isinstance(cache, PrefixKV):
            kk, vv = (k, v) if cache.ks is None else (torch.cat([cache.ks[i], k], 2), torch.cat([cache.vs[i], v], 2))
            if cache.new is not None:
                cache.new.append((k, v))
        else:
            end = start + T
            cache.ks[i].narrow(2, start, T).copy_(k)
            cache.vs[i].narrow(2, start, T).copy_(v)
            kk, vv = cache.ks[i].narrow(2, 0, end), cache.vs[i].narrow(2, 0, end)
        if torch.compiler.is_exporting():  # an ONNX graph: SDPA's decomposition expands K/V to every head
            out = grouped_attention(q, kk, vv, bias, c.head_dim**-0.5)
        else:
            out = F.scaled_dot_product_attention(q, kk, vv, attn_mask=bias, scale=c.head_dim**-0.5,
                                                 enable_gqa=c.num_heads != c.num_kv_heads)
        return torch.matmul(out.transpose(1, 2).reshape(B, T, c.num_heads * c.head_dim), b.o)

    @staticmethod
    def _mlp(b: FastBlock, a: torch.Tensor) -> torch.Tensor:
        if b.gu is not None:
            g, u = torch.matmul(a, b.gu).chunk(2, -1)
        else:
            g, u = torch.matmul(a, b.gate), torch.matmul(a, b.up)
        return torch.matmul(F.gelu(g, approximate="tanh") * u, b.down)

    # --- whole passes ------------------------------------------------------------------------------------------
    def run(self, x: torch.Tensor, cs: Rope, bias: torch.Tensor | None, cache: KVCache, start: int) -> torch.Tensor:
        """Plain (RMSNorm) blocks: x [B, T, W] at cache positions [start, start + T) -> x after the last block
        (no final norm). ``cs``: ``rope_tables_full`` of the T positions; ``bias``: [B, 1, T, start + T]."""
        for i, b in enumerate(self.blocks):
            x = x + self._attend(b, i, rms(x, b.norm1, b.eps1), cs, bias, cache, start)
            x = x + self._mlp(b, rms(x, b.norm2, b.eps2))
        return x

    def run_modulated(self, x: torch.Tensor, cs: Rope, bias: torch.Tensor | None, cache: KVCache | PrefixKV, start: int,
                      mods: Sequence[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """AdaRMS blocks (the expert): ``mods`` holds (1 + scale, shift, gate) [B, 1, W] of both norms of every
        block, in order (2 per block), precomputed for this call."""
        for i, b in enumerate(self.blocks):
            s1, t1, g1 = mods[2 * i]
            s2, t2, g2 = mods[2 * i + 1]
            a = torch.addcmul(t1, rms(x, None, b.eps1), s1)
            x = torch.addcmul(x, self._attend(b, i, a, cs, bias, cache, start), g1)
            a = torch.addcmul(t2, rms(x, None, b.eps2), s2)
            x = torch.addcmul(x, self._mlp(b, a), g2)
        return x
