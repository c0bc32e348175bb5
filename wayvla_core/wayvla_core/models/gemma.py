"""A Gemma-style decoder (the PaliGemma language model and the pi0.5 action expert are both this).

RMSNorm with Gemma's (1 + w) scale, rotary position embedding (half-split, as big_vision / HF Gemma),
multi-query / grouped-query attention via ``num_kv_heads``, GeGLU MLP (tanh GELU), pre-norm residual blocks,
a final norm and an LM head tied to the embedding. Attention always takes an explicit boolean mask
([B, T_query, T_key], True = may attend; see ``masks.py``) and an optional per-layer KV cache.

Embedding scale convention: ``Gemma.embed(ids)`` returns ``table[ids] * sqrt(width)`` (Gemma's normalizer);
``Gemma.forward`` takes embeddings and does *not* scale them, so image tokens from the vision projector enter
unscaled (the PaliGemma convention: HF divides image features by sqrt(width) before its model multiplies every
input by it; openpi scales only the language embeddings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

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
        xf = x.float()
        return xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (self._normalize(x) * (1.0 + self.weight.float())).to(x.dtype)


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
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        y = y * (1.0 + scale.float()) + shift.float()
        return y.to(x.dtype), (gate + self.gate_offset).to(x.dtype)


def rope(x: torch.Tensor, positions: torch.Tensor, base: float) -> torch.Tensor:
    """Rotary embedding, half-split layout. x [B, H, T, D], positions [B, T] (int) -> same shape as x."""
    d = x.shape[-1] // 2
    inv = base ** (-torch.arange(d, device=x.device, dtype=torch.float32) / d)  # [D/2]
    ang = positions.float()[:, None, :, None] * inv  # [B, 1, T, D/2]
    cos, sin = ang.cos(), ang.sin()
    x1, x2 = x.float()[..., :d], x.float()[..., d:]
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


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
        self, x: torch.Tensor, positions: torch.Tensor, mask: torch.Tensor, past_kv: KV | None = None
    ) -> tuple[torch.Tensor, KV]:
        """x [B, T, W], positions [B, T], mask [B, T, T_past + T] bool -> (out [B, T, W], (k, v) of the T new tokens).

        ``past_kv`` (k, v) are concatenated *before* the new keys, so mask columns are [past..., new...].
        """
        c = self.cfg
        B, T, _ = x.shape
        q = self.q_proj(x).view(B, T, c.num_heads, c.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(B, T, c.num_kv_heads, c.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(B, T, c.num_kv_heads, c.head_dim).transpose(1, 2)
        q, k = rope(q, positions, c.rope_base), rope(k, positions, c.rope_base)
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
        return self.o_proj(out.transpose(1, 2).reshape(B, T, c.num_heads * c.head_dim)), (k, v)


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
        positions: torch.Tensor,
        mask: torch.Tensor,
        past_kv: KV | None = None,
        cond: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, KV]:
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
        positions: torch.Tensor,
        mask: torch.Tensor,
        kv_cache: list[KV] | None = None,
    ) -> tuple[torch.Tensor, list[KV]]:
        """embeds [B, T, W] (already scaled), positions [B, T], mask [B, T, T_cache + T].

        Returns (hidden [B, T, W] after the final norm, new cache): per layer (k, v) covering the cached tokens
        followed by the T new ones, ready to pass back as ``kv_cache`` for the next pass.
        """
        if kv_cache is not None and len(kv_cache) != len(self.layers):
            raise ValueError(f"kv_cache has {len(kv_cache)} layers, the model has {len(self.layers)}")
        x = embeds
        new_cache: list[KV] = []
        for i, layer in enumerate(self.layers):
            past = kv_cache[i] if kv_cache is not None else None
            x, (k, v) = layer(x, positions, mask, past)
            if past is not None:
                k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
            new_cache.append((k, v))
        return self.norm(x), new_cache

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Tied LM head: hidden [..., W] -> [..., vocab]."""
        return hidden @ self.embed_tokens.weight.T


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
