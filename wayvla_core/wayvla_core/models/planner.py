"""The planner: a PaliGemma-style backbone that decodes waypoint plans with Token-AR or Block-AR (paper §4.1-4.2).

Prefix (one bidirectional group, openpi's pi0.5 layout): image tokens of each camera, the instruction, and the
discretized current state as a waypoint block with duration code 33. One prefill pass caches its K/V; the
action expert attends to the same cache (``prefill``).

Token-AR: the plan ``<wp> q.. g.. <dur> d`` is decoded one value token per pass (causal mask, inputs shifted by
one token); structural tokens are appended to the next pass's input without a pass of their own. A 7-block plan
takes 1 + 7 x value_slots passes (57 libero, 120 dual_arm).

Block-AR: blocks are bidirectional inside and causal across (mask ``ar`` True on each block's first token);
inputs are shifted by one block, so block k is predicted at the positions that hold block k-1. The first
input block is the current-state block (the same ids as in the prefix, duration code 33) plus a learned query
through a zero-initialized gate, so at init the model does not depend on the query. One pass per block, read
out by three LM-head calls (configuration, gripper, duration slots): at most 1 + M = 8 passes.

Both decoders are slot-constrained: every value slot's logits are masked to its token family
(``WaypointTokenizer.slot_mask``), so every decoded plan parses. Decoding stops at d = 0 (that terminal block
counts toward M) or after M blocks.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from wayvla_core.models import masks
from wayvla_core.models.compiled import Exported, PrefixKV, status_line
from wayvla_core.models.configs import OWN_VOCAB, WayvlaConfig
from wayvla_core.models.conv_vision import make_encoder
from wayvla_core.models.gemma import (
    KV,
    FastStack,
    Gemma,
    KVCache,
    Rope,
    _signature,
    attention_bias,
    pad_keyed,
    params_of,
    rms,
    rope_tables_full,
)
from wayvla_core.models.text import ByteTokenizer, TextTokenizer
from wayvla_core.models.vision import preprocess_image
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import END_CODE, WaypointTokenizer
from wayvla_core.types import PLANNER_COMPILE_MODES, VALUE_BINS, Observation, Plan

DECODERS = ("block_ar", "token_ar")


def median_bin(logits: torch.Tensor) -> torch.Tensor:
    """The bin where the softmax's cumulative probability first reaches 1/2: [..., n_bins] -> [...].

    Value bins are ordered (a normalized coordinate, 300 bins), so where a slot's distribution is spread over
    neighbouring bins its median is closer to the target on average than its mode (it minimizes the expected
    absolute error, the mode only the chance of hitting the bin exactly)."""
    cdf = torch.softmax(logits, -1).cumsum(-1)
    return (cdf < 0.5).sum(-1).clamp(max=logits.shape[-1] - 1)


@dataclass
class PrefixInputs:
    """A batch of planner prefixes, ready for ``prefill``."""

    images: torch.Tensor  # [B, n_cameras, 3, H, W] in [-1, 1]
    image_pad: torch.Tensor  # [B, n_cameras] bool, True = camera absent
    text_ids: torch.Tensor  # [B, max_text_len] int64
    text_pad: torch.Tensor  # [B, max_text_len] bool
    state_ids: torch.Tensor  # [B, block_len] int64: the current state as a duration-33 block

    @property
    def batch(self) -> int:
        return self.text_ids.shape[0]


@dataclass
class PrefixCache:
    """The prefilled prefix: per-layer K/V ([B, num_kv_heads, P, head_dim] each), its flags and next position."""

    kv: list[KV]
    pad: torch.Tensor  # [B, P] bool, True = padding
    ar: torch.Tensor  # [B, P] bool (all False: the prefix is bidirectional)
    next_pos: torch.Tensor  # [B] int64: RoPE position of the first token after the prefix
    state_ids: torch.Tensor  # [B, block_len], for the Block-AR first input


@dataclass
class DecodeResult:
    plans: list[Plan]
    ids: list[list[int]]  # per sample: plan token ids up to and including the terminal block (if any)
    passes: int  # serial backbone passes, prefill included
    pass_times_s: list[float]  # wall time of every pass (prefill first), s
    logits: list[torch.Tensor] = field(default_factory=list)  # per pass after prefill: raw logits of its slots
    raw_ids: torch.Tensor | None = None  # [B, T] the lockstep batch sequence before per-sample truncation
    prefix: PrefixCache | None = None  # the prefill this decode made (the expert can attend to it)


@dataclass
class _Cursor:
    """Cached decoding state after the prefill (the reference path): K/V, the flags of every cached position, next
    RoPE positions and the wall time of every pass so far (prefill first)."""

    cache: PrefixCache
    kv: list[KV]
    ar: torch.Tensor  # [B, P + decoded] bool
    pad: torch.Tensor  # [B, P + decoded] bool
    pos: torch.Tensor  # [B] int64
    times: list[float]


@dataclass
class _FastCursor:
    """Decoding state of the inference path: a KV cache preallocated for the prefix and the whole plan, written in
    place; the attention bias and the RoPE tables of every plan position, built once per decode (a pass slices
    them); the tied head's rows of each slot family, gathered once."""

    cache: PrefixCache
    kv: KVCache
    stack: FastStack
    P: int  # prefix length (cache positions)
    done: int  # plan positions fed so far
    bias: torch.Tensor  # [B, 1, T_plan, P + T_plan] additive, the plan positions' rows
    cs: tuple[torch.Tensor, torch.Tensor]  # rope_tables_full of the plan positions, [B, T_plan, 1, hd]
    heads: dict[str, torch.Tensor]  # family -> [W, n_family] (the tied head's rows, transposed)
    times: list[float]


def _dim(name: str) -> torch.export.Dim:
    """A dynamic dimension of an export: the positions a decode pass attends to before its own (``cached``) or the
    instruction tokens of a prefill (``text``). Made on first use: ``torch.export`` imports sympy, ~0.5 s of every
    process's start otherwise."""
    return torch.export.Dim(name, min=1, max=8192 if name == "cached" else 4096)


def _pass_dims(args: tuple) -> dict:
    """A decode pass's dynamic sizes: the cached positions (its bias spans them and its own n)."""
    cached = _dim("cached")
    return {"bias": {3: cached + args[0].shape[1]}, "ks": {3: cached}, "vs": {3: cached}}


def _prefill_dims(n: int) -> dict:
    """A prefill's dynamic sizes: the instruction's tokens (its prefix is them and ``n`` image and state tokens)."""
    text = _dim("text")
    p = text + n
    return {"text_ids": {1: text}, "cos": {1: p}, "sin": {1: p}, "bias": {2: p, 3: p}}


class PassGraph(nn.Module):
    """One decode pass over n new positions attending to the K/V cached so far, with the final norm: the
    tensors-only function that ``Exported`` hands to the ONNX exporter (emb [B, n, W], cos / sin [B, n, 1, hd], bias
    [B, 1, n, S + n], ks / vs [depth, B, KVH, S, hd]) -> (hidden [B, n, W], the n positions' K and V [depth, B,
    KVH, n, hd], for the caller's cache)."""

    def __init__(self, stack: FastStack, backbone: Gemma) -> None:
        super().__init__()
        self.stack, self.eps = stack, backbone.norm.eps
        with torch.inference_mode(False):  # a constant of the graph, not an inference tensor
            self.norm = 1.0 + backbone.norm.weight.detach().clone()

    def nbytes(self) -> int:
        return self.stack.nbytes()

    def forward(self, emb: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, bias: torch.Tensor, ks: torch.Tensor,
                vs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        new: list[tuple[torch.Tensor, torch.Tensor]] = []
        x = self.stack.run(emb, (cos, sin), bias, PrefixKV(ks, vs, new), ks.shape[3])
        return rms(x, self.norm, self.eps), torch.stack([k for k, _ in new]), torch.stack([v for _, v in new])


def prefix_embeddings(vision: nn.Module, backbone: Gemma, images: torch.Tensor, text_ids: torch.Tensor,
                      state_ids: torch.Tensor) -> torch.Tensor:
    """Images [B * n_cam, 3, H, W], instruction and state ids -> the prefix embeddings [B, P, W]: image tokens
    unscaled, ids x sqrt(width) (``Gemma.embed``)."""
    img = vision(images).reshape(state_ids.shape[0], -1, backbone.cfg.width)  # [B, n_cam * N, W]
    return torch.cat([img, backbone.embed(text_ids), backbone.embed(state_ids)], dim=1)


class PrefillGraph(nn.Module):
    """The prefix pass of the inference path: images through the vision tower, instruction and state ids embedded,
    one bidirectional pass of the backbone's blocks: the tensors-only function that ``Exported`` hands to the ONNX
    exporter (images [B * n_cam, 3, H, W], text_ids [B, T], state_ids [B, L], cos / sin [B, P, 1, hd], bias
    [B, 1, P, P]) -> the prefix's K and V [depth, B, KVH, P, hd], for the caller's cache. The vision tower and the
    embedding table are submodules (the exporter bakes them in); the final norm is not run (no prefix hidden state
    is read)."""

    def __init__(self, model: PlannerModel, stack: FastStack) -> None:
        super().__init__()
        self.vision, self.backbone, self.stack = model.vision, model.backbone, stack

    def nbytes(self) -> int:
        return self.stack.nbytes() + sum(p.numel() * p.element_size() for p in self.vision.parameters()) + \
            self.backbone.embed_tokens.weight.numel() * self.backbone.embed_tokens.weight.element_size()

    def forward(self, images: torch.Tensor, text_ids: torch.Tensor, state_ids: torch.Tensor, cos: torch.Tensor,
                sin: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        emb = prefix_embeddings(self.vision, self.backbone, images, text_ids, state_ids)
        new: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.stack.run(emb, (cos, sin), bias, PrefixKV(None, None, new), 0)
        return torch.stack([k for k, _ in new]), torch.stack([v for _, v in new])


class PlannerModel(nn.Module):
    def __init__(self, cfg: WayvlaConfig, tokenizer: WaypointTokenizer, text_tokenizer: TextTokenizer | None = None):
        super().__init__()
        if tokenizer.vocab_size != cfg.backbone.vocab_size:
            raise ValueError(
                f"waypoint tokenizer vocab_size {tokenizer.vocab_size} != backbone vocab_size {cfg.backbone.vocab_size}"
            )
        if tokenizer.profile.name != cfg.profile:
            raise ValueError(f"tokenizer profile {tokenizer.profile.name!r} != config profile {cfg.profile!r}")
        if text_tokenizer is None:
            if cfg.backbone.vocab_size != OWN_VOCAB:
                raise ValueError(
                    f"config {cfg.name!r} uses a {cfg.backbone.vocab_size}-id vocabulary: pass its instruction "
                    "tokenizer (e.g. PaliGemma's SentencePiece model, a local file) as text_tokenizer"
                )
            text_tokenizer = ByteTokenizer(cfg.max_text_len)
        self.cfg = cfg
        self.tok = tokenizer
        self.text_tokenizer = text_tokenizer
        self.profile = get_profile(cfg.profile)
        self.L = self.profile.block_len
        self.M = self.profile.max_blocks
        W = cfg.backbone.width
        self.vision = make_encoder(cfg.vision, W)
        self.backbone = Gemma(cfg.backbone)
        # Block-AR first-block query: added to the current-state block through a zero-initialized gate.
        self.first_query = nn.Parameter(torch.randn(self.L, W))  # unit scale, like the sqrt(W)-scaled embeddings
        self.first_query_gate = nn.Parameter(torch.zeros(W))
        fam = tokenizer.slot_families()
        self.families = fam
        bias = torch.zeros(self.L, cfg.backbone.vocab_size)
        bias.masked_fill_(~torch.from_numpy(tokenizer.family_masks()), float("-inf"))
        self.register_buffer("slot_bias", bias, persistent=False)  # [L, V]: 0 where allowed, -inf elsewhere
        self.value_pos = [i for i, f in enumerate(fam) if f in ("value", "gripper", "duration")]
        self.readout = {f: [i for i, g in enumerate(fam) if g == f] for f in ("value", "gripper", "duration")}
        for f in self.readout:  # the vocabulary ids of each family: the rows of the tied head a slot may use
            self.register_buffer(f"head_{f}", torch.from_numpy(tokenizer.family_ids(f)).long(), persistent=False)
        self.register_buffer("value_slot", torch.tensor([f in ("value", "gripper", "duration") for f in fam]),
                             persistent=False)

    # --- inputs -------------------------------------------------------------------------------------------
    def prepare(self, observations: Sequence[Observation]) -> PrefixInputs:
        """Observations -> prefix tensors (images resized and normalized, instruction and state tokenized)."""
        cams, size, p = self.cfg.cameras, self.cfg.image_size, self.profile
        if not observations:
            raise ValueError("prepare needs at least one observation")
        imgs, text, tpad, state = [], [], [], []
        for o in observations:
            missing = [c for c in cams if c not in o.images]
            if missing:
                raise ValueError(f"observation lacks camera(s) {missing}; this model is fed by {list(cams)}")
            imgs.append(torch.stack([preprocess_image(o.images[c], size) for c in cams]))
            ids, pad = self.text_tokenizer.encode(o.instruction)
            text.append(torch.as_tensor(ids))
            tpad.append(torch.as_tensor(pad))
            s = np.asarray(o.state, dtype=np.float64).reshape(-1)
            if s.shape[0] != p.action_dim:
                raise ValueError(f"state has {s.shape[0]} entries; profile {p.name!r} needs {p.action_dim}")
            closed = p.gripper_closed(s[p.n_config :]) if o.gripper_closed is None else \
                np.asarray(o.gripper_closed, dtype=bool).reshape(-1)
            if closed.shape[0] != p.n_gripper:
                raise ValueError(f"gripper_closed has {closed.shape[0]} entries; profile {p.name!r} has "
                                 f"{p.n_gripper} grippers")
            state.append(torch.tensor(self.tok.state_block(s, closed)))
        images = torch.stack(imgs)
        return PrefixInputs(
            images=images,
            image_pad=torch.zeros(images.shape[:2], dtype=torch.bool),
            text_ids=torch.stack(text).long(),
            text_pad=torch.stack(tpad).bool(),
            state_ids=torch.stack(state).long(),
        )

    def embed_prefix(self, x: PrefixInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (embeds [B, P, W], pad [B, P]). Image tokens unscaled, text and state ids x sqrt(width).

        Text columns that are padding in every sample are dropped: padding is never attended to and takes no
        RoPE position, so the result is exact and the prefill costs what the instruction's length costs.
        """
        images, text_ids, pad = self._prefix_tokens(x)
        return prefix_embeddings(self.vision, self.backbone, images, text_ids, x.state_ids), pad

    def _prefix_tokens(self, x: PrefixInputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (images [B * n_cam, 3, H, W] in the model's dtype, the used text columns' ids [B, T], pad [B, P])."""
        B, n_cam = x.images.shape[:2]
        used = ~x.text_pad.all(0)
        text_ids, text_pad = x.text_ids[:, used], x.text_pad[:, used]
        images = x.images.flatten(0, 1).to(self.first_query.dtype)  # a bf16 / fp16 model's own dtype
        img_pad = x.image_pad[:, :, None].expand(B, n_cam, self.cfg.vision.num_tokens).reshape(B, -1)
        pad = torch.cat([img_pad, text_pad, torch.zeros_like(x.state_ids, dtype=torch.bool)], dim=1)
        return images, text_ids, pad

    def first_block_input(self, state_ids: torch.Tensor) -> torch.Tensor:
        """The Block-AR input at block 0: the state block's embeddings + gate * learned query. [B, L, W]."""
        return self.backbone.embed(state_ids) + self.first_query_gate * self.first_query

    # --- prefill ------------------------------------------------------------------------------------------
    def prefill(self, x: PrefixInputs) -> PrefixCache:
        """One bidirectional pass over the prefix; returns its per-layer K/V (also what the expert attends to)."""
        emb, pad = self.embed_prefix(x)
        ar = torch.zeros_like(pad)
        pos = torch.cumsum(~pad, dim=1) - 1
        _, kv = self.backbone(emb, pos, masks.make_attn_mask(ar, pad))
        return PrefixCache(kv=kv, pad=pad, ar=ar, next_pos=(~pad).sum(1), state_ids=x.state_ids)

    prefix_kv = prefill  # the name the expert uses: the cached prefix K/V

    # --- shared helpers -----------------------------------------------------------------------------------
    def _max_blocks(self, max_blocks: int | None) -> int:
        if max_blocks is None:
            return self.M
        if not 1 <= max_blocks <= self.M:
            raise ValueError(f"max_blocks must be in 1..{self.M} (profile {self.profile.name!r}), got {max_blocks}")
        return max_blocks

    def _pick(
        self, h: torch.Tensor, family: str, allow_end: bool, temperature: float, generator: torch.Generator | None,
        head: torch.Tensor | None = None, value_bins: str = "mode",
    ) -> torch.Tensor:
        """Slot-constrained LM-head call: logits over ``family``'s ids only (the tied head's rows of that family,
        the same choice as masking the full-vocabulary logits to the slot mask, without computing the rest).
        h [..., W] -> chosen vocabulary ids [...]. ``head``: those rows, transposed, gathered once per decode.
        ``value_bins="median"``: a greedy value slot takes its distribution's median bin instead of its mode."""
        ids = getattr(self, f"head_{family}")
        logits = h @ (self.backbone.embed_tokens.weight[ids].T if head is None else head)
        logits = logits if logits.dtype == torch.float32 else logits.float()
        if family == "duration" and not allow_end:
            logits[..., END_CODE] = float("-inf")  # duration family ids are codes 0..33 in order
        if family == "value" and value_bins == "median" and temperature <= 0.0:
            return ids[median_bin(logits)]
        return ids[self._select(logits, temperature, generator)]

    @staticmethod
    def _select(masked: torch.Tensor, temperature: float, generator: torch.Generator | None) -> torch.Tensor:
        if temperature <= 0.0:
            return masked.argmax(-1)
        probs = F.softmax(masked / temperature, dim=-1)
        flat = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1, generator=generator)
        return flat.reshape(probs.shape[:-1])

    def _to_plans(self, ids: torch.Tensor, decoder: str, passes: int, times: list[float]) -> DecodeResult:
        plans, out = [], []
        for row in ids.tolist():
            n = len(row) // self.L
            for k in range(n):  # cut after the first terminal block
                if row[k * self.L + self.L - 1] == int(self.tok.duration_ids[END_CODE]):
                    n = k + 1
                    break
            row = row[: n * self.L]
            wps, ends = self.tok.decode_plan(row)
            plans.append(Plan(wps, ends, decoder=decoder, backbone_passes=passes, pass_times_s=list(times)))
            out.append(row)
        return DecodeResult(plans=plans, ids=out, passes=passes, pass_times_s=list(times))

    def _start(self, x: PrefixInputs) -> _Cursor:
        """Prefill (timed as the first pass) and open a decoding cursor on its cache."""
        t0 = time.perf_counter()
        cache = self.prefill(x)
        dt = time.perf_counter() - t0
        return _Cursor(cache=cache, kv=cache.kv, ar=cache.ar, pad=cache.pad, pos=cache.next_pos.clone(), times=[dt])

    def _prefill_into(self, x: PrefixInputs, extra: int) -> tuple[PrefixCache, KVCache, FastStack]:
        """The inference path's prefill: the prefix's K/V written into a cache with room for ``extra`` more positions.
        The PrefixCache holds views of the prefix part (decoding writes after it, never into it)."""
        images, text_ids, pad = self._prefix_tokens(x)
        B, P = pad.shape
        bb = self.backbone
        stack = bb.fast()
        kv = bb.new_cache(B, P + extra)
        c = bb.cfg
        ar = torch.zeros_like(pad)

        def tables() -> tuple[torch.Tensor, Rope]:  # the prefix's attention bias and RoPE tables
            pos = torch.cumsum(~pad, dim=1) - 1
            return attention_bias(masks.make_attn_mask(ar, pad), images.dtype), rope_tables_full(pos, c.head_dim,
                                                                                                 c.rope_base)

        bias, cs = pad_keyed(self, "_prefix_tables", pad, (images.dtype,), tables)
        run = None
        if self.compiled_prefill is not None:  # ONNX Runtime; the weights baked in are part of the key
            key = (tuple(images.shape), tuple(x.state_ids.shape), images.dtype, images.device, stack.signature,
                   _signature([*params_of([self.vision]), bb.embed_tokens.weight]))
            run = self.compiled_prefill.pick(key, lambda: PrefillGraph(self, stack))
        if run is not None:
            ks, vs = run(images, text_ids, x.state_ids, cs[0], cs[1], bias)
            kv.k[:, :, :, :P].copy_(ks)
            kv.v[:, :, :, :P].copy_(vs)
        else:
            bb(prefix_embeddings(self.vision, bb, images, text_ids, x.state_ids), cs, bias, cache=kv, stack=stack)
        cache = PrefixCache(kv=kv.layers(P), pad=pad, ar=ar, next_pos=(~pad).sum(1), state_ids=x.state_ids)
        return cache, kv, stack

    def prefill_fast(self, x: PrefixInputs) -> PrefixCache:
        """``prefill`` through the inference path (no autograd): the same K/V within float rounding."""
        return self._prefill_into(x, 0)[0]

    def _start_fast(self, x: PrefixInputs, plan_ar: torch.Tensor) -> _FastCursor:
        """Prefill (timed as the first pass) into a cache with room for the plan positions whose causal flags are
        ``plan_ar`` [B, T_plan]; the attention bias and RoPE tables of those positions are built here, once."""
        t0 = time.perf_counter()
        B, T = plan_ar.shape
        cache, kv, stack = self._prefill_into(x, T)
        P, dev = cache.pad.shape[1], plan_ar.device
        ar_all = torch.cat([cache.ar, plan_ar], 1)
        pad_all = torch.cat([cache.pad, torch.zeros_like(plan_ar)], 1)
        c, w = self.backbone.cfg, self.backbone.embed_tokens.weight
        bias = attention_bias(masks.cached_mask(ar_all, pad_all, T), w.dtype)
        cs = rope_tables_full(cache.next_pos[:, None] + torch.arange(T, device=dev), c.head_dim, c.rope_base)
        heads = {f: w[getattr(self, f"head_{f}")].t().contiguous() for f in self.readout}
        dt = time.perf_counter() - t0
        return _FastCursor(cache=cache, kv=kv, stack=stack, P=P, done=0, bias=bias, cs=cs, heads=heads, times=[dt])

    def _fast_pass(self, cur: _FastCursor, emb: torch.Tensor) -> torch.Tensor:
        """One inference pass over the next n plan positions emb [B, n, W]; -> hidden [B, n, W] (final norm)."""
        n, t0 = emb.shape[1], cur.done
        start = cur.P + t0
        bias = cur.bias[:, :, t0 : t0 + n, : start + n]
        cs = (cur.cs[0][:, t0 : t0 + n], cur.cs[1][:, t0 : t0 + n])
        cur.done = t0 + n
        exported = None if self.compiled_passes is None else self.compiled_passes.get(n)
        if exported is None and self.compiled_passes is not None:  # this pass length's first pass exports it
            exported = self.compiled_passes[n] = Exported(describe=lambda key: f"{key[0][1]}-token passes",
                                                          dynamic=_pass_dims)
        if exported is not None:  # ONNX Runtime; the weights baked in are part of the key
            key = (tuple(emb.shape), emb.dtype, emb.device, cur.stack.signature,
                   _signature([self.backbone.norm.weight]))
            run = exported.pick(key, lambda: PassGraph(cur.stack, self.backbone))
            if run is not None:
                h, k, v = run(emb, cs[0], cs[1], bias, cur.kv.k[:, :, :, :start], cur.kv.v[:, :, :, :start])
                cur.kv.k[:, :, :, start : start + n].copy_(k)
                cur.kv.v[:, :, :, start : start + n].copy_(v)
                return h
        h, _ = self.backbone(emb, cs, bias, cache=cur.kv, start=start, stack=cur.stack)
        return h

    def compile_passes(self, mode: str = "onnx") -> None:
        """Run the prefill (``compile_prefill``) and the decode passes after it (Token-AR's and Block-AR's alike)
        through ONNX Runtime (``"onnx"``: each pass length exported on its first pass, checked against eager, eager
        with the reason where the export fails or disagrees, and for other shapes or weights changed since) or eager
        (``"eager"``). The cached length is a dynamic dimension: one export serves every pass of that length."""
        self.compile_prefill(mode)
        self.__dict__["compiled_passes"] = {} if mode == "onnx" else None

    def compile_prefill(self, mode: str = "onnx") -> None:
        """Run the inference path's prefill (``prefill_fast``, the planner's first pass and the expert's prefix: vision
        tower, embeddings and the bidirectional pass, one graph ``PrefillGraph``) through ONNX Runtime (``"onnx"``:
        exported on its first call, checked against eager, eager with the reason where it cannot, and for another
        batch, image size or weights changed since) or eager (``"eager"``). The instruction's length is a dynamic
        dimension: one export serves every instruction. An export already made is kept by a second ``"onnx"`` (a
        co-located planner and expert share it)."""
        if mode not in PLANNER_COMPILE_MODES:
            raise ValueError(f"planner compile mode must be one of {PLANNER_COMPILE_MODES}, got {mode!r}")
        if mode == "eager":
            self.__dict__["compiled_prefill"] = None
        elif self.compiled_prefill is None:
            n = self.cfg.vision.num_tokens * len(self.cfg.cameras) + self.L  # the prefix's tokens besides the text
            self.__dict__["compiled_prefill"] = Exported(describe=lambda key: "the prefill",
                                                         dynamic=lambda a: _prefill_dims(n))

    compiled_passes: dict[int, Exported] | None = None  # pass length -> its export; a plain attribute
    compiled_prefill: Exported | None = None  # the prefill's export; a plain attribute

    @property
    def compile_status(self) -> str:
        if self.compiled_passes is None and self.compiled_prefill is None:
            return "eager (not asked to compile)"
        prefill = status_line(self.compiled_prefill, "prefill")
        if self.compiled_passes is None:
            return f"{prefill}; decode passes eager"
        if not self.compiled_passes:
            return f"{prefill}; decode passes not exported yet (each pass length exports on its first pass)"
        return "; ".join([prefill, *(e.status for _, e in sorted(self.compiled_passes.items()))])

    def _cached_pass(self, cur: _Cursor, emb: torch.Tensor, ar: torch.Tensor) -> torch.Tensor:
        """One backbone pass over n new inputs emb [B, n, W] (causal flags ar [B, n], no padding) attending to
        everything cached so far; advances the cursor. -> hidden [B, n, W]."""
        B, n = ar.shape
        dev = emb.device
        cur.ar = torch.cat([cur.ar, ar], 1)
        cur.pad = torch.cat([cur.pad, torch.zeros(B, n, dtype=torch.bool, device=dev)], 1)
        p = cur.pos[:, None] + torch.arange(n, device=dev)
        h, cur.kv = self.backbone(emb, p, masks.cached_mask(cur.ar, cur.pad, n), cur.kv)
        cur.pos = cur.pos + n
        return h

    def _finish(self, ids: torch.Tensor, decoder: str, cur: _Cursor | _FastCursor,
                logits: list[torch.Tensor]) -> DecodeResult:
        res = self._to_plans(ids, decoder, len(cur.times), cur.times)
        res.logits, res.raw_ids, res.prefix = logits, ids, cur.cache
        return res

    @staticmethod
    def _check_value_bins(value_bins: str) -> None:
        if value_bins not in VALUE_BINS:
            raise ValueError(f"value_bins must be one of {VALUE_BINS}, got {value_bins!r}")

    def _check_decoder(self, decoder: str) -> None:
        if decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {decoder!r}")

    # --- Token-AR -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def decode_token_ar(
        self,
        x: PrefixInputs,
        temperature: float = 0.0,
        generator: torch.Generator | None = None,
        max_blocks: int | None = None,
        keep_logits: bool = False,
        allow_end: bool = True,
        fast: bool | None = None,
        value_bins: str = "mode",
    ) -> DecodeResult:
        """One prefill, then one pass per value token. ``allow_end=False`` masks the d = 0 code (fixed-horizon
        plans of ``max_blocks`` blocks, e.g. for cost measurements). ``fast`` (default: in eval mode) runs the
        inference path (preallocated cache, tables built once); ``fast=False`` the reference path. ``value_bins``
        (``VALUE_BINS``): a greedy value slot's bin, the most probable (the paper's argmax) or the median."""
        self._check_value_bins(value_bins)
        M, L = self._max_blocks(max_blocks), self.L
        fast = (not self.training) if fast is None else fast
        B, dev = x.batch, x.text_ids.device
        T = M * L
        cur = self._start_fast(x, masks.token_ar(B, T, dev)) if fast else self._start(x)
        heads = cur.heads if fast else {}
        # seq[:, :n]: every plan token so far (decoded and structural); seq[:, fed:n] is the next pass's input
        seq = torch.empty((B, T), dtype=torch.long, device=dev)
        seq[:, 0] = self.tok.WP_ID
        n, fed = 1, 0
        done = torch.zeros(B, dtype=torch.bool, device=dev)
        logits_kept: list[torch.Tensor] = []
        end_id = int(self.tok.duration_ids[END_CODE])
        for k in range(M):
            for j in range(1, L):
                fam = self.families[j]
                if fam == "dur":  # structural: joins the next pass's input, no pass of its own
                    seq[:, n] = self.tok.DUR_ID
                    n += 1
                    continue
                t0 = time.perf_counter()
                emb = self.backbone.embed(seq[:, fed:n])
                if fast:
                    h = self._fast_pass(cur, emb)[:, -1]
                else:
                    h = self._cached_pass(cur, emb, torch.ones(emb.shape[:2], dtype=torch.bool, device=dev))[:, -1]
                fed = n
                seq[:, n] = self._pick(h, fam, allow_end, temperature, generator, heads.get(fam), value_bins)
                n += 1
                cur.times.append(time.perf_counter() - t0)
                if keep_logits:  # full-vocabulary logits, for checks
                    logits_kept.append(self.backbone.logits(h))
            done |= seq[:, n - 1] == end_id
            if bool(done.all()) or k == M - 1:
                break
            seq[:, n] = self.tok.WP_ID
            n += 1
        return self._finish(seq[:, :n], "token_ar", cur, logits_kept)

    # --- Block-AR -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def decode_block_ar(
        self,
        x: PrefixInputs,
        temperature: float = 0.0,
        generator: torch.Generator | None = None,
        max_blocks: int | None = None,
        keep_logits: bool = False,
        allow_end: bool = True,
        fast: bool | None = None,
        value_bins: str = "mode",
    ) -> DecodeResult:
        """One prefill, then one pass per block (see ``decode_token_ar`` for the options)."""
        self._check_value_bins(value_bins)
        M, L = self._max_blocks(max_blocks), self.L
        fast = (not self.training) if fast is None else fast
        B, dev = x.batch, x.text_ids.device
        cur = self._start_fast(x, masks.block_ar(B, M, L, dev)) if fast else self._start(x)
        heads = cur.heads if fast else {}
        block_flags = masks.block_ar(B, 1, L, dev)
        blocks: list[torch.Tensor] = []
        done = torch.zeros(B, dtype=torch.bool, device=dev)
        logits_kept: list[torch.Tensor] = []
        skeleton = torch.full((B, L), self.tok.WP_ID, dtype=torch.long, device=dev)
        skeleton[:, [i for i, f in enumerate(self.families) if f == "dur"]] = self.tok.DUR_ID
        end_id = int(self.tok.duration_ids[END_CODE])
        for k in range(M):
            t0 = time.perf_counter()
            # input block k: the first-block query, then the previous block (inputs shifted by one block)
            inp = self.first_block_input(cur.cache.state_ids) if k == 0 else self.backbone.embed(blocks[-1])
            if fast:
                h = self._fast_pass(cur, inp)
            else:
                h = self._cached_pass(cur, inp, block_flags)
            ids = skeleton.clone()
            for f, idx in self.readout.items():  # three LM-head calls: configuration, gripper, duration slots
                ids[:, idx] = self._pick(h[:, idx], f, allow_end, temperature, generator, heads.get(f), value_bins)
            cur.times.append(time.perf_counter() - t0)
            if keep_logits:  # full-vocabulary logits of the value slots, for checks
                logits_kept.append(self.backbone.logits(h[:, self.value_pos]))
            blocks.append(ids)
            done |= ids[:, -1] == end_id
            if bool(done.all()):
                break
        return self._finish(torch.cat(blocks, 1), "block_ar", cur, logits_kept)

    def decode(self, x: PrefixInputs, decoder: str = "block_ar", **kw) -> DecodeResult:
        self._check_decoder(decoder)
        return (self.decode_block_ar if decoder == "block_ar" else self.decode_token_ar)(x, **kw)

    # --- full-sequence (training / reference) forwards ----------------------------------------------------
    def _full_forward(self, x: PrefixInputs, plan_emb: torch.Tensor, plan_ar: torch.Tensor, plan_pad: torch.Tensor):
        pre, pre_pad = self.embed_prefix(x)
        emb = torch.cat([pre, plan_emb], 1)
        pad = torch.cat([pre_pad, plan_pad], 1)
        ar = torch.cat([torch.zeros_like(pre_pad), plan_ar], 1)
        pos = torch.cumsum(~pad, 1) - 1
        h, _ = self.backbone(emb, pos, masks.make_attn_mask(ar, pad))
        return h[:, pre.shape[1] :]  # hidden of the plan positions

    def token_ar_hidden(self, x: PrefixInputs, plan_ids: torch.Tensor, plan_pad: torch.Tensor) -> torch.Tensor:
        """Uncached Token-AR forward: hidden at plan position t predicts plan token t + 1. [B, T, W]."""
        B, T = plan_ids.shape
        return self._full_forward(x, self.backbone.embed(plan_ids), masks.token_ar(B, T, plan_ids.device), plan_pad)

    def block_ar_hidden(self, x: PrefixInputs, plan_ids: torch.Tensor, plan_pad: torch.Tensor) -> torch.Tensor:
        """Uncached Block-AR forward: hidden of input block k (= plan block k - 1, or the first query) predicts
        plan block k at the same slot. plan_ids [B, K*L] -> [B, K*L, W]."""
        B, T = plan_ids.shape
        L = self.L
        if T % L:
            raise ValueError(f"Block-AR targets must be whole blocks of {L} ids, got length {T}")
        first = self.first_block_input(x.state_ids)
        emb = torch.cat([first, self.backbone.embed(plan_ids[:, : T - L])], 1)
        in_pad = torch.cat([torch.zeros_like(plan_pad[:, :L]), plan_pad[:, : T - L]], 1)
        return self._full_forward(x, emb, masks.block_ar(B, T // L, L, plan_ids.device), in_pad)

    def loss(self, x: PrefixInputs, plan_ids: torch.Tensor, plan_pad: torch.Tensor, decoder: str,
             input_ids: torch.Tensor | None = None, return_hidden: bool = False):
        """Cross-entropy over the value slots (config, gripper, duration) of the targets, logits masked to each
        slot's family. Both decoders take the same targets: plan_ids [B, K*L] whole blocks, plan_pad True where
        a sample has fewer blocks. ``input_ids`` (same shape; default plan_ids) are the teacher-forced inputs,
        e.g. with perturbed values (the targets stay exact)."""
        self._check_decoder(decoder)
        B, T = plan_ids.shape
        L = self.L
        inp = plan_ids if input_ids is None else input_ids
        if inp.shape != plan_ids.shape:
            raise ValueError(f"input_ids {tuple(inp.shape)} must have the targets' shape {tuple(plan_ids.shape)}")
        slot = torch.arange(T, device=plan_ids.device) % L  # block position of every target
        if decoder == "token_ar":
            h = self.token_ar_hidden(x, inp, plan_pad)[:, :-1]  # position t predicts t + 1
            tgt, tslot, tpad = plan_ids[:, 1:], slot[1:], plan_pad[:, 1:]
        else:
            h = self.block_ar_hidden(x, inp, plan_pad)
            tgt, tslot, tpad = plan_ids, slot, plan_pad
        keep = self.value_slot[tslot][None, :] & ~tpad  # [B, T']
        logits = self.backbone.logits(h[keep]).float() + self.slot_bias[tslot.expand(B, -1)[keep]]
        ce = F.cross_entropy(logits, tgt[keep])
        return (ce, h, tpad) if return_hidden else ce  # hidden [B, T', W] of the positions, tpad True = padding

    # --- targets ------------------------------------------------------------------------------------------
    def targets(self, plans: Sequence[Sequence[int]]) -> tuple[torch.Tensor, torch.Tensor]:
        """Plan id lists (whole blocks, <= M) -> (ids [B, K*L], pad [B, K*L]) padded to the longest plan."""
        L = self.L
        for i, p in enumerate(plans):
            if len(p) == 0 or len(p) % L or len(p) // L > self.M:
                raise ValueError(f"plan {i} has {len(p)} ids; it needs 1..{self.M} whole blocks of {L} ids")
        T = max(len(p) for p in plans)
        ids = torch.full((len(plans), T), self.tok.WP_ID, dtype=torch.long)
        pad = torch.ones(len(plans), T, dtype=torch.bool)
        for i, p in enumerate(plans):
            ids[i, : len(p)] = torch.tensor(p)
            pad[i, : len(p)] = False
        return ids, pad


def num_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
