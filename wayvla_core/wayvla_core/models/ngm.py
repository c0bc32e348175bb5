"""Normalized goal modulation (paper §4.3, eq. 5) and the goal perturbations shared by both routes.

The goal of a segment, (q_i, g_i), reaches the expert through two routes:
  * suffix tokens (every mode): the normalized endpoint and the gripper command are tokens of the suffix;
  * the deep route (`naive`, `ngm`): r = MLP([Δ̂; e(g_i)]) with Δ̂ = (q_i - s_i)/σ_Δ, added to every layer's AdaRMS
    condition as φ(t) + g(t)·r (ngm) or φ(t) + r (naive). The MLP's output projection is zero-initialized, so at
    initialization r = 0 and the expert is exactly the suffix-only expert.
NGM training perturbs the goal seen by BOTH routes (endpoint noise σ_c in the Δ̂ domain, and replacement by a learned
null goal with probability p_null); otherwise the clean suffix endpoint would leak the label past the regularization.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

MODES = ("suffix", "naive", "ngm")
GATE_T0, GATE_T1 = 0.2, 0.5  # gate closed for t <= 0.2, open for t >= 0.5 (t = 1 is noise)


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"unknown conditioning mode {mode!r}; choose one of {', '.join(MODES)}")
    return mode


def phase_gate(t: torch.Tensor) -> torch.Tensor:
    """g(t) = clip((t - 0.2)/0.3, 0, 1): the deep route acts only in the coarse (noisy) phase of denoising."""
    return ((t - GATE_T0) / (GATE_T1 - GATE_T0)).clamp(0.0, 1.0)


@dataclass
class Goal:
    """A segment goal in the normalized domain, as both routes see it."""

    delta: torch.Tensor  # [B, n_config] Δ̂ = (q - s)/σ_Δ
    closed: torch.Tensor  # [B, n_gripper] long 0/1
    null: torch.Tensor  # [B] bool: the goal was replaced by the learned null goal


def perturb_goal(
    delta: torch.Tensor, closed: torch.Tensor, sigma_c: float, p_null: float, generator: torch.Generator | None = None
) -> Goal:
    """NGM's training perturbation: Δ̂ + σ_c·ε, and with probability p_null the goal is dropped (null)."""
    noise = torch.randn(delta.shape, generator=generator, device=delta.device, dtype=delta.dtype)
    null = torch.rand(delta.shape[0], generator=generator, device=delta.device) < p_null
    return Goal(delta + sigma_c * noise, closed, null)


class GoalModulation(nn.Module):
    """The deep route: [Δ̂; e(g)] -> MLP (zero-init output) -> r, the residual of every layer's AdaRMS condition."""

    def __init__(self, n_config: int, n_gripper: int, cond_dim: int, hidden: int | None = None, grip_dim: int = 16):
        super().__init__()
        hidden = hidden or cond_dim
        self.n_config, self.n_gripper = n_config, n_gripper
        self.grip_embed = nn.Embedding(2, grip_dim)  # e(g): open / closed, shared by the arms
        d_in = n_config + n_gripper * grip_dim
        self.null_goal = nn.Parameter(torch.zeros(d_in))  # learned null embedding of the whole goal input
        self.fc1 = nn.Linear(d_in, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, cond_dim)
        nn.init.normal_(self.null_goal, std=0.02)
        self.zero_output()

    def zero_output(self) -> None:
        """r = 0: with a zero output projection NGM starts as the suffix-only expert."""
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, goal: Goal) -> torch.Tensor:
        e = self.grip_embed(goal.closed.long()).flatten(1)  # [B, n_gripper*grip_dim]
        x = torch.cat([goal.delta, e], dim=-1)
        x = torch.where(goal.null[:, None], self.null_goal.to(x.dtype).expand_as(x), x)
        return self.out(F.silu(self.fc2(F.silu(self.fc1(x)))))  # r: [B, cond_dim]


def modulated_condition(phi: torch.Tensor, r: torch.Tensor | None, t: torch.Tensor, mode: str) -> torch.Tensor:
    """AdaRMS condition of every expert layer: φ(t) (suffix), φ(t) + r (naive) or φ(t) + g(t)·r (ngm)."""
    if mode == "suffix" or r is None:
        return phi
    if mode == "naive":
        return phi + r
    return phi + phase_gate(t)[:, None].to(phi.dtype) * r
