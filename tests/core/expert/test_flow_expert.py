"""Flow matching conventions of the expert, its masked loss, and a tiny expert learning a conditional distribution."""

from __future__ import annotations

import pytest
import torch

from wayvla_core.models.expert import ActionExpert, sample_time, time_embedding
from wayvla_core.models.gemma import Gemma, GemmaConfig
from wayvla_core.models.masks import make_attn_mask, prefix_ar

torch.set_num_threads(1)  # tiny models: threads only add overhead on the shared 2-core machine
CFG = GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16, vocab_size=64)
NC, NG, D = 3, 1, 8
A = NC + NG


def prefix(batch: int, n: int = 5):
    torch.manual_seed(0)
    pad = torch.zeros(batch, n, dtype=torch.bool)
    pad[:, -2:] = True
    pos = (torch.cumsum(~pad, 1) - 1).clamp(min=0)
    with torch.no_grad():
        _, kv = Gemma(CFG)(torch.randn(batch, n, CFG.width), pos, make_attn_mask(prefix_ar(batch, n), pad))
    return kv, pad


def toy_batch(batch: int, g: torch.Generator):
    """Actions ramp linearly from s to the goal q over the chunk; the gripper dims follow the command."""
    s = torch.rand(batch, A, generator=g) * 2 - 1
    q = torch.rand(batch, NC, generator=g) * 1.6 - 0.8
    closed = torch.randint(0, 2, (batch, NG), generator=g)
    frac = torch.linspace(1 / D, 1, D)[None, :, None]
    ramp = s[:, None, :NC] + (q - s[:, :NC])[:, None] * frac
    a = torch.cat([ramp, (closed.float() * 2 - 1)[:, None].expand(-1, D, -1)], -1)
    return s, q, closed, torch.full((batch,), D), a


def test_time_distribution():
    t = sample_time(100_000, generator=torch.Generator().manual_seed(0))
    assert t.min() >= 0.001 and t.max() <= 1.0
    assert t.mean().item() == pytest.approx(0.6 * 0.999 + 0.001, abs=0.01)  # E[Beta(1.5, 1)] = 0.6
    assert (t > 0.5).float().mean().item() == pytest.approx(1 - 0.5**1.5, abs=0.01)  # the noisy end weighs more


def test_time_embedding_distinguishes_times():
    e = time_embedding(torch.tensor([0.0, 0.1, 0.9, 1.0]), 32)
    assert e.shape == (4, 32) and torch.all(torch.cdist(e, e) + torch.eye(4) > 0.1)


def test_conventions_with_the_oracle_velocity():
    """t = 1 is noise, x_t = t·ε + (1 - t)·a, target ε - a: the exact field (x - a)/t gives zero loss and Euler
    integration from pure noise lands on a."""
    kv, pad = prefix(4)
    e = ActionExpert(CFG, NC, NG, horizon=D)
    s, q, closed, dur, a = toy_batch(4, torch.Generator().manual_seed(1))
    e.velocity = lambda kv_, pad_, x, t, *rest: (x - a) / t[:, None, None]
    assert e.fm_loss(kv, pad, a, torch.ones(4, D), s, q, closed, dur).item() == pytest.approx(0.0, abs=1e-8)
    out = e.sample(kv, pad, s, q, closed, dur, noise=torch.randn(4, D, A), steps=10, fast=False)
    assert torch.allclose(out, a, atol=1e-5)


def test_loss_ignores_invalid_steps():
    kv, pad = prefix(4)
    e = ActionExpert(CFG, NC, NG, horizon=D)
    e.velocity = lambda kv_, pad_, x, *rest: torch.zeros_like(x)  # loss = masked mean of |ε - a|²
    s, q, closed, dur, a = toy_batch(4, torch.Generator().manual_seed(2))
    valid = torch.ones(4, D, dtype=torch.bool)
    valid[:, 5:] = False
    b = a.clone()
    b[:, 5:] += 100.0  # garbage beyond the end of the episode
    la = e.fm_loss(kv, pad, a, valid, s, q, closed, dur, generator=torch.Generator().manual_seed(3))
    lb = e.fm_loss(kv, pad, b, valid, s, q, closed, dur, generator=torch.Generator().manual_seed(3))
    lc = e.fm_loss(kv, pad, b, torch.ones_like(valid), s, q, closed, dur, generator=torch.Generator().manual_seed(3))
    assert la.item() == pytest.approx(lb.item(), rel=1e-6) and lc > 10 * la


def test_sample_checks_noise_shape_and_steps():
    kv, pad = prefix(2)
    e = ActionExpert(CFG, NC, NG, horizon=D).eval()
    s, q, closed, dur, _ = toy_batch(2, torch.Generator().manual_seed(4))
    with pytest.raises(ValueError, match="noise must have shape"):
        e.sample(kv, pad, s, q, closed, dur, noise=torch.zeros(2, D + 1, A))
    with pytest.raises(ValueError, match="denoising steps"):
        e.sample(kv, pad, s, q, closed, dur, steps=0)
    with pytest.raises(ValueError, match="layers"):
        e.sample(kv[:1], pad, s, q, closed, dur)


@pytest.mark.parametrize("mode,min_corr", [("suffix", 0.8), ("ngm", 0.5)])
def test_tiny_expert_learns_a_conditional_distribution(mode, min_corr):
    """NGM trains on a goal noised by σ_c = 0.7 (and no image to cross-check here), so it follows it less tightly."""
    torch.manual_seed(0)
    B = 16
    kv, pad = prefix(B)
    e = ActionExpert(CFG, NC, NG, horizon=D, conditioning=mode)
    e.sigma_delta.fill_(0.5)
    opt = torch.optim.AdamW(e.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(5)
    losses = []
    for _ in range(200):
        s, q, closed, dur, a = toy_batch(B, g)
        loss = e.fm_loss(kv, pad, a, torch.ones(B, D), s, q, closed, dur, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-20:]) / 20 < 0.4 * sum(losses[:20]) / 20
    e.eval()
    s, q, closed, dur, a = toy_batch(B, torch.Generator().manual_seed(99))
    out = e.sample(kv, pad, s, q, closed, dur, noise=torch.randn(B, D, A, generator=torch.Generator().manual_seed(7)))
    end = out[:, -1, :NC]  # the chunk ends at the commanded goal ...
    corr = torch.corrcoef(torch.stack([end.flatten(), q.flatten()]))[0, 1]
    assert corr > min_corr, f"final actions do not follow the goal (corr {corr:.2f})"
    assert (end - q).abs().mean() < 0.35  # goals spread over [-0.8, 0.8]: a goal-blind guess errs by ~0.55
    grip = out[:, :, NC:].mean(1).squeeze(-1)  # ... and the gripper dims follow the command
    assert torch.all((grip > 0) == closed.squeeze(-1).bool())


def test_openpi_expert_weights_map_onto_ours_with_openpi_gates():
    from wayvla_core.models.expert import OPENPI_NAMES, load_openpi_expert

    src = ActionExpert(CFG, NC, NG, horizon=D)
    with torch.no_grad():
        for n, p in src.named_parameters():
            if ".dense." in n:
                p.normal_(std=0.05)
    back = {v: k for k, v in OPENPI_NAMES.items()}
    openpi = {f"{back.get(k.split('.')[0], k.split('.')[0])}.{k.partition('.')[2]}": v
              for k, v in src.state_dict().items()
              if k.startswith(("blocks", "final_norm", "action_in", "action_out", "time_in", "time_out"))}
    assert "layers.0.input_layernorm.dense.weight" in openpi and "time_mlp_in.weight" in openpi
    dst = ActionExpert(CFG, NC, NG, horizon=D, conditioning="ngm")
    rest = load_openpi_expert(dst, openpi)
    assert any(k.startswith("ngm.") for k in rest) and "state_in.weight" in rest
    assert all(m.gate_offset == 0.0 for m in dst.modules() if hasattr(m, "gate_offset") and not torch.is_tensor(
        m.gate_offset))
    assert torch.equal(dst.blocks[1].mlp.down_proj.weight, src.blocks[1].mlp.down_proj.weight)
    again = ActionExpert(CFG, NC, NG, horizon=D, conditioning="ngm")  # the offset travels with the state dict
    again.load_state_dict(dst.state_dict())
    assert again.blocks[0].input_layernorm.gate_offset == 0.0
    with pytest.raises(ValueError, match="no counterpart"):
        load_openpi_expert(dst, {"lm_head.weight": torch.zeros(1)})


@pytest.mark.parametrize("mode,offset", [("suffix", 1.0), ("naive", 1.0), ("ngm", 1.0), ("ngm", 0.0)])
def test_fast_inference_path_equals_the_training_network(mode, offset):
    kv, pad = prefix(3)
    e = ActionExpert(CFG, NC, NG, horizon=D, conditioning=mode).eval()
    with torch.no_grad():
        for n, p in e.named_parameters():
            if ".dense." in n or n.startswith(("ngm.out", "final_norm")):
                p.normal_(std=0.1)
        e.gate_offset.fill_(offset)
    e._apply_gate_offset()
    s, q, closed, dur, _ = toy_batch(3, torch.Generator().manual_seed(8))
    noise = torch.randn(3, D, A)
    slow = e.sample(kv, pad, s, q, closed, dur, noise=noise, steps=5, fast=False)
    fast = e.sample(kv, pad, s, q, closed, dur, noise=noise, steps=5, fast=True)
    assert torch.allclose(slow, fast, atol=1e-5), (slow - fast).abs().max()
    assert not torch.allclose(slow, noise, atol=1e-2)
