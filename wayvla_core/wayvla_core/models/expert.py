"""The flow-matching action expert (pi0.5's, as openpi builds it) with three goal-conditioning modes.

Shared attention: the expert has the backbone's depth and head layout but its own weights; at layer l its queries
attend to the backbone's cached prefix K/V of layer l (images + instruction + state, computed once per segment) and
to the suffix. The suffix is [s_i, q_i, g_i, d_i, x_t^1..x_t^D]: four conditioning tokens (suffix conditioning,
the baseline) and D = 32 noisy action tokens. Every norm is AdaRMS on cond = φ(t) (+ the NGM residual).

Flow matching, openpi's conventions: t = 1 is noise, x_t = t·ε + (1 - t)·a, the network predicts v ≈ ε - a,
t ~ Beta(1.5, 1)·0.999 + 0.001; inference integrates dx/dt = v from t = 1 to 0 with Euler steps.
All actions, states and goals here are in the normalized domain ([-1, 1] per dimension, NormStats).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from wayvla_core.models import masks
from wayvla_core.models.compiled import Compiled, Exported, PrefixKV, StackedCache
from wayvla_core.models.gemma import (
    AdaRMSNorm,
    Block,
    FastStack,
    GemmaConfig,
    KVCache,
    Rope,
    _signature,
    attention_bias,
    init_weights,
    pad_keyed,
    params_of,
    rms,
    rope_tables_full,
)
from wayvla_core.models.ngm import Goal, GoalModulation, check_mode, modulated_condition, perturb_goal, phase_gate
from wayvla_core.types import COMPILE_MODES

KV = list[tuple[torch.Tensor, torch.Tensor]]  # per layer (k, v): [B, num_kv_heads, T_prefix, head_dim]
N_COND_TOKENS = 4  # s_i, q_i, g_i, d_i


def sample_time(batch: int, device: torch.device | str = "cpu", generator: torch.Generator | None = None) -> Tensor:
    """t ~ Beta(1.5, 1)·0.999 + 0.001 (openpi): more weight on the noisy end. Beta(a, 1) = U^(1/a)."""
    u = torch.rand(batch, generator=generator, device=device)
    return u.pow(1.0 / 1.5) * 0.999 + 0.001


def time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """Sinusoidal embedding of t in [0, 1] (openpi's posemb_sincos): [B] -> [B, dim]."""
    if dim % 2:
        raise ValueError(f"time embedding width must be even, got {dim}")
    frac = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** frac
    x = t.float()[:, None] * (2 * math.pi / period)[None, :]
    return torch.cat([torch.sin(x), torch.cos(x)], dim=-1)


class ActionExpert(nn.Module):
    """v_θ(x_t, t | prefix K/V, s_i, q_i, g_i, d_i) over a chunk of D actions."""

    def __init__(
        self,
        cfg: GemmaConfig,
        n_config: int,
        n_gripper: int,
        horizon: int = 32,
        conditioning: str = "suffix",
        sigma_c: float = 0.7,
        p_null: float = 0.15,
    ):
        super().__init__()
        self.cfg, self.mode = cfg, check_mode(conditioning)
        self.n_config, self.n_gripper, self.horizon = n_config, n_gripper, horizon
        self.action_dim = n_config + n_gripper
        self.sigma_c, self.p_null = sigma_c, p_null
        w = cfg.width
        # σ_Δ of the data (normalized units): set from the checkpoint's config.json, its one home
        self.register_buffer("sigma_delta", torch.ones(n_config), persistent=False)
        self.time_in = nn.Linear(w, w)
        self.time_out = nn.Linear(w, w)
        self.action_in = nn.Linear(self.action_dim, w)
        self.state_in = nn.Linear(self.action_dim, w)
        self.goal_in = nn.Linear(n_config, w)
        self.grip_in = nn.Linear(n_gripper, w)
        self.dur_embed = nn.Embedding(horizon + 1, w)
        self.type_embed = nn.Parameter(torch.zeros(N_COND_TOKENS + 1, w))  # s, q, g, d, action
        nn.init.normal_(self.type_embed, std=0.02)
        self.blocks = nn.ModuleList([Block(cfg, cond_dim=w) for _ in range(cfg.depth)])
        self.final_norm = AdaRMSNorm(w, w)
        self.action_out = nn.Linear(w, self.action_dim)
        if self.mode != "suffix":
            self.ngm = GoalModulation(n_config, n_gripper, w)
        if self.mode == "ngm":  # the null goal as the suffix route sees it (the deep route has its own)
            self.null_q = nn.Parameter(torch.randn(w) * 0.02)
            self.null_g = nn.Parameter(torch.randn(w) * 0.02)
        # AdaRMS residual gate = dense(c) + offset: 1 for our zero-init training, 0 for openpi's pi0.5 weights.
        # A buffer, so a checkpoint restores it; a load hook hands it to every norm.
        self.register_buffer("gate_offset", torch.ones(()))
        self.register_load_state_dict_post_hook(lambda m, _: m._apply_gate_offset())
        init_weights(self)  # Normal(0.02) linears; AdaRMS modulation stays zero
        if self.mode != "suffix":
            self.ngm.zero_output()  # r = 0 at init (init_weights re-randomized it)

    def _apply_gate_offset(self) -> None:
        for m in self.modules():
            if isinstance(m, AdaRMSNorm):
                m.gate_offset = float(self.gate_offset)

    # --- goal ---------------------------------------------------------------------------------------------
    def make_goal(
        self, state: torch.Tensor, q: torch.Tensor, closed: torch.Tensor, generator: torch.Generator | None = None
    ) -> Goal:
        """Δ̂ = (q - s)/σ_Δ; in training, NGM perturbs it (noise σ_c, null with p) for both routes at once."""
        delta = (q - state[:, : self.n_config]) / self.sigma_delta
        if self.mode == "ngm" and self.training:
            return perturb_goal(delta, closed, self.sigma_c, self.p_null, generator)
        null = torch.zeros(delta.shape[0], dtype=torch.bool, device=delta.device)
        return Goal(delta, closed.long(), null)

    def cond_tokens(self, state: torch.Tensor, goal: Goal, duration: torch.Tensor) -> torch.Tensor:
        """The four conditioning tokens [B, 4, w]; the suffix endpoint is s + σ_Δ·Δ̂, i.e. the perturbed goal."""
        q_seen = state[:, : self.n_config] + self.sigma_delta * goal.delta
        tq = self.goal_in(q_seen)
        tg = self.grip_in(goal.closed.to(state.dtype) * 2 - 1)
        if self.mode == "ngm":
            tq = torch.where(goal.null[:, None], self.null_q.to(tq.dtype), tq)
            tg = torch.where(goal.null[:, None], self.null_g.to(tg.dtype), tg)
        td = self.dur_embed(duration.long().clamp(0, self.horizon))
        return torch.stack([self.state_in(state), tq, tg, td], dim=1) + self.type_embed[:N_COND_TOKENS]

    def condition(self, t: torch.Tensor, r: torch.Tensor | None) -> torch.Tensor:
        """φ(t) (+ g(t)·r): the AdaRMS condition of every layer, [B, w]."""
        phi = time_embedding(t, self.cfg.width).to(self.time_in.weight.dtype)
        phi = F.silu(self.time_out(F.silu(self.time_in(phi))))
        return modulated_condition(phi, r, t, self.mode)

    # --- network ------------------------------------------------------------------------------------------
    def layout(self, prefix_pad: torch.Tensor, n_actions: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(mask [B, S, P + S], positions [B, S]) of the suffix S = 4 + D over the prefix: the same every step."""
        B, dev = prefix_pad.shape[0], prefix_pad.device
        n_suf = N_COND_TOKENS + n_actions
        ar = torch.cat([masks.prefix_ar(B, prefix_pad.shape[1], dev), masks.suffix_ar(B, n_suf, dev)], 1)
        pad = torch.cat([prefix_pad.bool(), torch.zeros(B, n_suf, dtype=torch.bool, device=dev)], 1)
        n_valid = (~prefix_pad.bool()).sum(1, keepdim=True)  # suffix positions follow the valid prefix tokens
        return masks.cached_mask(ar, pad, n_suf), n_valid + torch.arange(n_suf, device=dev)[None]

    def velocity(
        self,
        prefix_kv: KV,
        prefix_pad: torch.Tensor,
        x_t: torch.Tensor,
        t: torch.Tensor,
        ctok: torch.Tensor,
        r: torch.Tensor | None,
        layout: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """One network evaluation: x_t [B, D, A], t [B] -> v [B, D, A]. The prefix K/V is only read."""
        if len(prefix_kv) != len(self.blocks):
            raise ValueError(f"prefix K/V has {len(prefix_kv)} layers; the expert has {len(self.blocks)}")
        mask, positions = layout if layout is not None else self.layout(prefix_pad, x_t.shape[1])
        x = torch.cat([ctok, self.action_in(x_t) + self.type_embed[N_COND_TOKENS]], dim=1)  # [B, 4 + D, w]
        cond = self.condition(t, r)
        for block, kv in zip(self.blocks, prefix_kv, strict=True):
            x, _ = block(x, positions, mask, past_kv=kv, cond=cond)
        y, _ = self.final_norm(x[:, N_COND_TOKENS:], cond)  # the final norm's gate has no residual to scale
        return self.action_out(y)

    def _routes(
        self, state: torch.Tensor, q: torch.Tensor, closed: torch.Tensor, duration: torch.Tensor, generator=None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        goal = self.make_goal(state, q, closed, generator)
        r = self.ngm(goal) if self.mode != "suffix" else None
        return self.cond_tokens(state, goal, duration), r

    def fm_loss(
        self,
        prefix_kv: KV,
        prefix_pad: torch.Tensor,
        actions: torch.Tensor,
        valid: torch.Tensor,
        state: torch.Tensor,
        q: torch.Tensor,
        closed: torch.Tensor,
        duration: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Masked flow-matching loss: mean over valid (step, dim) entries of |v - (ε - a)|².

        actions [B, D, A] normalized; valid [B, D] or [B, D, A] (True where the step is real data).
        """
        B = actions.shape[0]
        ctok, r = self._routes(state, q, closed, duration, generator)
        t = sample_time(B, actions.device, generator).to(actions.dtype)
        eps = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * actions
        v = self.velocity(prefix_kv, prefix_pad, x_t, t, ctok, r)
        m = valid.to(v.dtype)
        m = m[..., None].expand_as(v) if m.dim() == 2 else m
        return ((v - (eps - actions)) ** 2 * m).sum() / m.sum().clamp(min=1.0)

    @torch.no_grad()
    def sample(
        self,
        prefix_kv: KV,
        prefix_pad: torch.Tensor,
        state: torch.Tensor,
        q: torch.Tensor,
        closed: torch.Tensor,
        duration: torch.Tensor,
        noise: torch.Tensor | None = None,
        steps: int = 10,
        fast: bool = True,
    ) -> torch.Tensor:
        """Euler integration from t = 1 (noise) to t = 0: [B, D, A] normalized actions. Reuses prefix_kv.

        ``fast`` runs the same network with the step-invariant work hoisted out of the loop (``_denoise_fast``);
        ``fast=False`` calls ``velocity`` (the training path) at every step."""
        if steps < 1:
            raise ValueError(f"the number of denoising steps must be >= 1, got {steps}")
        if len(prefix_kv) != len(self.blocks):
            raise ValueError(f"prefix K/V has {len(prefix_kv)} layers; the expert has {len(self.blocks)}")
        B, out_dtype = state.shape[0], state.dtype
        shape = (B, self.horizon, self.action_dim)
        x = torch.randn(shape, device=state.device, dtype=state.dtype) if noise is None else noise.to(state)
        if tuple(x.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(x.shape)}")
        wd = self.action_in.weight.dtype  # a bf16 / fp16 expert computes in its own dtype, answers in the inputs'
        state, q, x = state.to(wd), q.to(wd), x.to(wd)
        if fast:
            sched = self._schedule(steps, x.dtype, x.device)
            ctok, rw = self._routes_fast(state, q, closed, duration, sched.w)
            flat = sched.mods(rw, x.shape[0])  # [steps, B, n_norms 3 w]: every norm's (1 + s, t, g)
            return self._denoise_fast(prefix_kv, x, ctok, flat, self._tables(prefix_pad, x.dtype), steps).to(out_dtype)
        ctok, r = self._routes(state, q, closed, duration)  # the goal routes do not depend on t
        layout = self.layout(prefix_pad, self.horizon)
        dt = 1.0 / steps
        for k in range(steps):
            t = torch.full((B,), 1.0 - k * dt, device=x.device, dtype=x.dtype)
            x = x - dt * self.velocity(prefix_kv, prefix_pad, x, t, ctok, r, layout)
        return x.to(out_dtype)

    def _tables(self, prefix_pad: torch.Tensor, dtype: torch.dtype) -> tuple[Rope, torch.Tensor]:
        """The suffix's RoPE tables and attention bias [B, 1, S, P + S] over the prefix (``pad_keyed``)."""
        def make() -> tuple[Rope, torch.Tensor]:
            mask, positions = self.layout(prefix_pad, self.horizon)
            return rope_tables_full(positions, self.cfg.head_dim, self.cfg.rope_base), attention_bias(mask, dtype)

        return pad_keyed(self, "_suffix_tables", prefix_pad, (self.horizon, dtype), make)

    def _routes_fast(self, state: torch.Tensor, q: torch.Tensor, closed: torch.Tensor, duration: torch.Tensor,
                     w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(conditioning tokens [B, 4, w], the goal route through the norms' modulation W r [B, M] or None): two
        dozen small ops eager, one ONNX Runtime call once exported (``compile_denoise("onnx")``)."""
        compiled = self.compiled_routes
        if compiled is not None:
            routes = [m for n, m in self._modules.items() if n not in ("blocks", "action_in", "action_out")]
            key = (tuple(state.shape), tuple(q.shape), tuple(closed.shape), state.dtype, state.device,
                   _signature([*params_of(routes), *self._parameters.values(), self.sigma_delta, w]))
            run = compiled.pick(key, lambda: RoutesGraph(self, w))
            if run is not None:
                out = run(state, q, closed.long(), duration.long())
                return (out[0], out[1]) if isinstance(out, tuple) else (out, None)
        ctok, r = self._routes(state, q, closed, duration)
        return ctok, None if r is None else F.linear(r, w)

    def _denoise_fast(
        self, prefix_kv: KV, x: torch.Tensor, ctok: torch.Tensor, flat: torch.Tensor,
        tables: tuple[Rope, torch.Tensor], steps: int,
    ) -> torch.Tensor:
        """``steps`` Euler steps of exactly ``velocity``'s network, for inference. The time schedule is known in
        advance, so every layer's AdaRMS (scale, shift, gate) for all steps is a cached schedule plus the goal route's
        part, one small matmul (``ModSchedule``); the RoPE tables and the attention bias are built once per prefix
        layout (``_tables``); the prefix K/V is copied once into a cache with room for the suffix, whose K/V every
        step writes in place; q|k|v and gate|up run as one matmul each (``FastStack``, derived weights). Per step
        only the blocks' matrix products, attention and a few elementwise ops remain."""
        c, (cs, bias) = self.cfg, tables
        B, dt = x.shape[0], 1.0 / steps
        stack = FastStack.of(self, self.blocks)
        act_bias = self.action_in.bias + self.type_embed[N_COND_TOKENS]  # the action tokens' input bias, once
        out = (self.action_in.weight, act_bias, self.action_out, self.final_norm.eps)
        compiled, key = self.compiled, (tuple(x.shape), x.dtype, x.device, dt)
        if isinstance(compiled, Exported):  # ONNX Runtime, its weights baked in: they are part of the key
            # the graph's constants: the blocks' derived weights (a new FastStack when they change) and the action
            # projections
            key = (*key, stack.signature, _signature([self.action_in.weight, self.action_in.bias, self.type_embed,
                                                      *params_of([self.action_out])]))
            graph = lambda: EulerStepGraph(stack, out, dt)  # noqa: E731
            if compiled.pick(key, graph) is not None:
                ks = torch.stack([k.expand(B, -1, -1, -1) for k, _ in prefix_kv])  # [depth, B, KVH, P, hd]
                vs = torch.stack([v.expand(B, -1, -1, -1) for _, v in prefix_kv])
                step_mods = flat[:, :, None]  # [steps, B, 1, n_norms 3 w]: the graph splits it with one node
                run, fixed = None, (ctok, cs[0], cs[1], bias, ks, vs)
                for k in range(steps):  # picked again after the first step: the first call's first step exports
                    if k == 1 and (run := compiled.pick(key, graph)) is not None:  # ONNX Runtime: its feed, once
                        fixed = tuple(np.ascontiguousarray(t.numpy()) for t in fixed)
                        step_mods = np.ascontiguousarray(step_mods.numpy())
                    elif k < 2:
                        run = compiled.pick(key, graph) or graph()
                    x = run(x, *fixed, step_mods[k])
                return x
            compiled = None  # not exported for this key: the eager steps below
        mods = flat.view(steps, B, -1, 3, 1, c.width).permute(0, 2, 3, 1, 4, 5).contiguous()  # [steps, n, 3, B, 1, w]
        P, S = prefix_kv[0][0].shape[2], bias.shape[2]
        kv0 = prefix_kv[0][0]
        cache = KVCache(c.depth, B, c.num_kv_heads, P + S, c.head_dim, kv0.dtype, kv0.device)
        cache.put([(k.expand(B, -1, -1, -1), v.expand(B, -1, -1, -1)) for k, v in prefix_kv])
        if compiled is not None and compiled.eager is euler_loop:  # every step in one compiled call
            loop = compiled.pick(key)
            if loop is not euler_loop:
                return loop(stack, x, ctok, cs, bias, StackedCache(cache.k, cache.v), mods, out, dt)
            compiled = None  # not compiled for this key: the eager steps below
        for k in range(steps):
            step = euler_step if compiled is None else compiled.pick(key)
            if step is euler_step:  # its (1 + scale, shift, gate) as lists: indexing a tensor costs an op each; the
                # compiled code takes the step's tensor and indexes it inside its graph (one input, not 3 x n_norms)
                mk = [tuple(m.unbind(0)) for m in mods[k].unbind(0)]
                x = euler_step(stack, x, ctok, cs, bias, cache, mk, out, dt)
            else:  # the cache as its two stacked tensors: in-place writes to one input each, not to 2 x depth views
                x = step(stack, x, ctok, cs, bias, StackedCache(cache.k, cache.v), mods[k], out, dt)
        return x

    def _schedule(self, steps: int, dtype: torch.dtype, device: torch.device) -> ModSchedule:
        """The modulation of ``steps`` Euler steps less its goal part (cached; rebuilt when a weight it reads
        changes)."""
        norms = [n for b in self.blocks for n in (b.input_layernorm, b.post_attention_layernorm)] + [self.final_norm]
        sig = (steps, dtype, device, _signature([*params_of([self.time_in, self.time_out, *norms]), self.gate_offset]))
        cached = self.__dict__.get("_mod_schedule")
        if cached is not None and cached.signature == sig:
            return cached
        with torch.inference_mode(False), torch.no_grad():  # plain tensors, whatever mode the caller is in
            ts = torch.tensor([1.0 - k / steps for k in range(steps)], device=device, dtype=dtype)
            phi = self.condition(ts, None)  # [steps, w]
            w = torch.cat([n.dense.weight for n in norms])  # [n_norms 3 w, w]
            off = torch.tensor([1.0, 0.0, float(self.gate_offset)], device=device, dtype=w.dtype)[:, None]
            base = (F.linear(phi, w, torch.cat([n.dense.bias for n in norms])).view(steps, len(norms), 3, -1) + off)
            route = {"suffix": torch.zeros_like(ts), "naive": torch.ones_like(ts)}.get(self.mode, phase_gate(ts))
            cached = ModSchedule(sig, base.view(steps, 1, -1), route.to(w.dtype).view(steps, 1, 1), w.detach())
        self.__dict__["_mod_schedule"] = cached  # a plain attribute: never in the state dict
        return cached

    # --- compiled inference -----------------------------------------------------------------------------------
    def compile_denoise(self, mode: str = "step") -> None:
        """Run ``sample(fast=True)``'s Euler steps through ``torch.compile`` (inductor: the step's elementwise ops
        fused into C++ loops around the same matrix products): ``"step"`` compiles one step (called ``steps``
        times), ``"loop"`` all the steps as one graph (faster, a longer compile); or ``"onnx"``: one step exported
        to ONNX (``EulerStepGraph``) and run by ONNX Runtime; ``"eager"`` runs eager. The first call compiles or
        exports for its shapes (seconds; torch.compile's code is cached on disk for later processes) and is checked
        against eager; a failure or a mismatch leaves the eager steps in use (``compiled.status`` says why). Later
        calls never recompile: other shapes or step sizes (and, for ``onnx``, changed weights) run the eager steps.
        The prefix length is a dynamic dimension (it follows the instruction), so one compilation serves every
        instruction."""
        if mode not in COMPILE_MODES:
            raise ValueError(f"compile mode must be one of {COMPILE_MODES}, got {mode!r}")
        self.__dict__["compiled_routes"] = None
        if mode == "onnx":
            P = torch.export.Dim("prefix", min=1, max=4096)
            self.__dict__["compiled"] = Exported(
                describe=lambda key: f"x {key[0]}, one step",
                dynamic=lambda a: {"bias": {3: P + a[4].shape[2]}, "ks": {3: P}, "vs": {3: P}},  # P + S keys
            )
            self.__dict__["compiled_routes"] = Exported(describe=lambda key: "the goal routes")
            return
        fn = {"step": euler_step, "loop": euler_loop}.get(mode)
        self.__dict__["compiled"] = None if fn is None else Compiled(
            fn, describe=lambda key: f"x {key[0]}, {'one step' if fn is euler_step else 'all steps'}",
            dynamic=lambda a: [(a[4], -1), (a[5].ks, -2), (a[5].vs, -2)],  # bias and cache: P + S keys
        )

    compiled: Compiled | Exported | None = None  # a plain attribute: never in the state dict
    compiled_routes: Exported | None = None  # the goal routes' export (with ``"onnx"``); a plain attribute


@dataclass
class ModSchedule:
    """Every norm's AdaRMS (1 + scale, shift, gate) at each step of a fixed Euler schedule, less its goal part. The
    modulation is linear in its condition φ(t_k) + g(t_k)·r, and φ(t_k) is known once the step count is: per call
    only the route r's part W r remains (one small matmul instead of the time MLP and the norms' matmul)."""

    signature: tuple
    base: Tensor  # [steps, 1, M]: W φ(t_k) + b + (1, 0, gate offset); M = n_norms 3 w, (norm, (s, t, g), w) order
    route: Tensor  # [steps, 1, 1]: the route's weight at t_k (ngm g(t_k), naive 1, suffix 0)
    w: Tensor  # [M, w]: the norms' modulation matrices, stacked

    def mods(self, rw: Tensor | None, batch: int) -> Tensor:
        """-> [steps, B, M] for the routes through the norms' modulation, W r [B, M] (None: no route)."""
        if rw is None:
            return self.base.expand(-1, batch, -1).contiguous()
        return torch.addcmul(self.base, self.route, rw[None])


def euler_step(stack: FastStack, x: torch.Tensor, ctok: torch.Tensor, cs: tuple[torch.Tensor, torch.Tensor],
               bias: torch.Tensor, cache: KVCache | StackedCache | PrefixKV,
               mods: Sequence[tuple[torch.Tensor, ...]], out: tuple, dt: float) -> torch.Tensor:
    """One Euler step of the inference path: x [B, D, A] at t -> x at t - dt. The cache holds the prefix and
    room for the suffix, last (its capacity is P + 4 + D), or (``PrefixKV``) the prefix alone. ``mods``: this
    step's (1 + scale, shift, gate) of every norm, the final norm's last; ``out``: (action_in weight, its bias + the
    action type embedding, the action_out module, the final norm's eps)."""
    w_in, b_in, action_out, eps = out
    h = torch.cat([ctok, F.linear(x, w_in, b_in)], dim=1)  # [B, 4 + D, w]
    h = stack.run_modulated(h, cs, bias, cache, cache.ks[0].shape[-2] - h.shape[1], mods[:-1])
    s1, t1, _ = mods[-1]
    y = torch.addcmul(t1, rms(h[:, N_COND_TOKENS:], None, eps), s1)
    return x - dt * action_out(y)


def euler_loop(stack: FastStack, x: torch.Tensor, ctok: torch.Tensor, cs: tuple[torch.Tensor, torch.Tensor],
               bias: torch.Tensor, cache: KVCache | StackedCache, mods: torch.Tensor, out: tuple,
               dt: float) -> torch.Tensor:
    """Every Euler step (``mods`` [steps, n_norms, 3, B, 1, w]): ``euler_step`` ``steps`` times, one function to
    compile as one graph."""
    for k in range(mods.shape[0]):
        x = euler_step(stack, x, ctok, cs, bias, cache, mods[k], out, dt)
    return x


class EulerStepGraph(nn.Module):
    """``euler_step`` over a ``PrefixKV`` with its weights and step size bound: the tensors-only function that
    ``Exported`` hands to the ONNX exporter (``x`` [B, D, A], cos / sin [B, S, 1, hd], bias [B, 1, S, P + S], ks /
    vs [depth, B, KVH, P, hd], mods: this step's (1 + scale, shift, gate) of every norm, [B, 1, n_norms 3 w])."""

    def __init__(self, stack: FastStack, out: tuple, dt: float) -> None:
        super().__init__()
        w_in, b_in, self.action_out, self.eps = out
        self.stack, self.dt = stack, dt
        with torch.inference_mode(False):  # constants of a graph, not inference tensors
            self.w_in, self.b_in = w_in.detach().clone(), b_in.detach().clone()

    def nbytes(self) -> int:
        return self.stack.nbytes() + sum(t.numel() * t.element_size() for t in (self.w_in, self.b_in))

    def forward(self, x: Tensor, ctok: Tensor, cos: Tensor, sin: Tensor, bias: Tensor, ks: Tensor, vs: Tensor,
                mods: Tensor) -> Tensor:
        out = (self.w_in, self.b_in, self.action_out, self.eps)
        m = mods.split(self.stack.cfg.width, -1)  # 3 [B, 1, w] a norm: one Split node, no rank to squeeze away
        norms = [m[i: i + 3] for i in range(0, len(m), 3)]
        return euler_step(self.stack, x, ctok, (cos, sin), bias, PrefixKV(ks, vs), norms, out, self.dt)


class RoutesGraph(nn.Module):
    """The inference path's goal routes (``ActionExpert._routes``) and the deep route through every norm's modulation
    matrix ``w``, as a tensors-only module for ``Exported``: (state [B, A], q [B, n], closed [B, n_g] long, duration
    [B] long) -> (conditioning tokens [B, 4, w], W r [B, M]), the tokens alone for a suffix expert."""

    def __init__(self, expert: ActionExpert, w: Tensor) -> None:
        super().__init__()
        self.expert = expert
        with torch.inference_mode(False):  # a constant of the graph, not an inference tensor
            self.w = w.detach().clone()

    def forward(self, state: Tensor, q: Tensor, closed: Tensor, duration: Tensor) -> Tensor | tuple[Tensor, Tensor]:
        ctok, r = self.expert._routes(state, q, closed, duration)
        return ctok if r is None else (ctok, F.linear(r, self.w))


OPENPI_NAMES = {"action_in_proj": "action_in", "action_out_proj": "action_out", "time_mlp_in": "time_in",
                "time_mlp_out": "time_out", "layers": "blocks", "norm": "final_norm"}


def load_openpi_expert(expert: ActionExpert, tensors: dict[str, torch.Tensor]) -> list[str]:
    """Copy pi0.5's expert (``weights.expert_tensors``: ``layers.*``, ``norm.*``, ``action_in_proj``, ``time_mlp_*``)
    into ``expert``, the 32-dim padded action projections sliced to the robot's dims, and switch its AdaRMS gates to
    openpi's ``x + y·gate`` (offset 0); the loading logic is ``weights.copy_expert_tensors``. Returns the keys of
    ours that the checkpoint has no counterpart for (the suffix conditioning tokens and NGM route keep their init)."""
    from wayvla_core.models.weights import copy_expert_tensors

    return [k for k in copy_expert_tensors(expert, tensors).kept_init if k != "gate_offset"]
