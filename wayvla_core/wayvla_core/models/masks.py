"""The one attention-mask convention of wayvla (openpi / big_vision ``make_attn_mask``).

Every token carries a flag ``ar``: True starts a new causal group. Token i may attend to token j iff
``cumsum(ar)[j] <= cumsum(ar)[i]`` and j is not padding. Four layouts use it:

    prefix (images, instruction, state)  all False          -> bidirectional
    Token-AR plan tokens                 True on every one  -> causal, token by token
    Block-AR plan blocks                 True on each first -> bidirectional inside a block, causal across
    expert suffix                        True on its first  -> sees the prefix, the prefix does not see it

Masks are boolean, True = may attend, shaped [B, T_query, T_key].
"""

from __future__ import annotations

import torch


def make_attn_mask(ar: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """ar, pad: [B, T] bool (pad True = padding) -> [B, T, T] bool, True where query i may attend key j."""
    if ar.shape != pad.shape or ar.dim() != 2:
        raise ValueError(f"ar and pad must both be [B, T]; got {tuple(ar.shape)} and {tuple(pad.shape)}")
    c = torch.cumsum(ar.to(torch.int64), dim=1)
    return (c[:, None, :] <= c[:, :, None]) & ~pad.bool()[:, None, :]


def _flags(batch: int, n: int, device: torch.device | str | None, first_true_every: int | None) -> torch.Tensor:
    ar = torch.zeros(batch, n, dtype=torch.bool, device=device)
    if first_true_every is not None:
        ar[:, ::first_true_every] = True
    return ar


def prefix_ar(batch: int, n: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Prefix: one bidirectional group."""
    return _flags(batch, n, device, None)


def token_ar(batch: int, n: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Token-AR plan tokens: each token is its own causal group."""
    return _flags(batch, n, device, 1)


def block_ar(batch: int, n_blocks: int, block_len: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Block-AR plan: a new group at the first token of every block."""
    return _flags(batch, n_blocks * block_len, device, block_len)


def suffix_ar(batch: int, n: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Expert suffix: one group that starts after the prefix (bidirectional inside the suffix)."""
    ar = _flags(batch, n, device, None)
    ar[:, :1] = True
    return ar


def cached_mask(ar_all: torch.Tensor, pad_all: torch.Tensor, n_new: int) -> torch.Tensor:
    """The last ``n_new`` rows of ``make_attn_mask(ar_all, pad_all)``: [B, n_new, T_all], for a pass over a KV cache."""
    c = torch.cumsum(ar_all.to(torch.int64), dim=1)
    return (c[:, None, :] <= c[:, -n_new:, None]) & ~pad_all.bool()[:, None, :]
