"""NGM (paper eq. 5): the phase gate, the zero-initialized deep route, and the goal perturbations of training."""

from __future__ import annotations

import pytest
import torch

from wayvla_core.models.expert import ActionExpert
from wayvla_core.models.gemma import Gemma, GemmaConfig
from wayvla_core.models.masks import make_attn_mask, prefix_ar
from wayvla_core.models.ngm import GoalModulation, check_mode, modulated_condition, phase_gate

torch.set_num_threads(1)  # tiny models: threads only add overhead on the shared 2-core machine
CFG = GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16, vocab_size=64)
NC, NG, D = 3, 2, 8


def prefix(batch: int, n: int = 5, seed: int = 0):
    torch.manual_seed(seed)
    pad = torch.zeros(batch, n, dtype=torch.bool)
    pad[:, -1] = True
    pos = (torch.cumsum(~pad, 1) - 1).clamp(min=0)
    with torch.no_grad():
        _, kv = Gemma(CFG)(torch.randn(batch, n, CFG.width), pos, make_attn_mask(prefix_ar(batch, n), pad))
    return kv, pad


def inputs(batch: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(batch, NC + NG, generator=g) * 2 - 1
    q = torch.rand(batch, NC, generator=g) * 2 - 1
    closed = torch.randint(0, 2, (batch, NG), generator=g)
    dur = torch.randint(1, D + 1, (batch,), generator=g)
    return s, q, closed, dur


def test_gate_closed_early_open_late_linear_between():
    t = torch.tensor([0.0, 0.1, 0.2, 0.35, 0.5, 0.7, 1.0])
    assert phase_gate(t).tolist() == pytest.approx([0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0])


def test_condition_per_mode():
    phi, r, t = torch.ones(3, 4), torch.full((3, 4), 2.0), torch.tensor([0.1, 0.35, 0.9])
    assert torch.equal(modulated_condition(phi, r, t, "suffix"), phi)
    assert torch.equal(modulated_condition(phi, r, t, "naive"), phi + r)  # naive: no gate
    assert torch.allclose(modulated_condition(phi, r, t, "ngm")[:, 0], torch.tensor([1.0, 2.0, 3.0]))


def test_unknown_mode_is_rejected():
    with pytest.raises(ValueError, match="suffix, naive, ngm"):
        check_mode("deep")
    with pytest.raises(ValueError, match="conditioning mode"):
        ActionExpert(CFG, NC, NG, horizon=D, conditioning="film")


def test_goal_mlp_output_is_zero_at_init():
    m = GoalModulation(NC, NG, 32)
    e = ActionExpert(CFG, NC, NG, horizon=D, conditioning="ngm").eval()
    s, q, closed, _ = inputs(16)
    assert torch.count_nonzero(e.ngm(e.make_goal(s, q, closed))) == 0
    assert m.out.weight.abs().sum() == 0


@pytest.mark.parametrize("mode", ["naive", "ngm"])
def test_deep_route_at_init_equals_suffix_only_expert(mode):
    kv, pad = prefix(6)
    torch.manual_seed(3)
    base = ActionExpert(CFG, NC, NG, horizon=D, conditioning="suffix").eval()
    with torch.no_grad():  # a "trained" suffix expert: its AdaRMS modulation is no longer zero
        for name, p in base.named_parameters():
            if ".dense." in name or name.startswith("final_norm"):
                p.normal_(std=0.05)
    deep = ActionExpert(CFG, NC, NG, horizon=D, conditioning=mode).eval()
    missing, unexpected = deep.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith(("ngm.", "null_")) for k in missing)
    s, q, closed, dur = inputs(6)
    noise = torch.randn(6, D, NC + NG)
    a = base.sample(kv, pad, s, q, closed, dur, noise=noise)
    b = deep.sample(kv, pad, s, q, closed, dur, noise=noise)
    assert torch.equal(a, b)
    # ... and once trained the deep route does change the output (the switch is not a no-op).
    with torch.no_grad():
        deep.ngm.out.weight.normal_(std=0.5)
    assert not torch.allclose(deep.sample(kv, pad, s, q, closed, dur, noise=noise), a, atol=1e-4)


def _routes_seen(expert: ActionExpert, kv, pad, s, q, closed, dur):
    """Run one training loss and capture what each route received: suffix endpoint input and deep-route input."""
    seen = {}
    h1 = expert.goal_in.register_forward_hook(lambda m, i, o: seen.__setitem__("q_suffix", (i[0].clone(), o.clone())))
    h2 = expert.ngm.fc1.register_forward_hook(lambda m, i, o: seen.__setitem__("deep", i[0].clone()))
    orig = expert.cond_tokens
    expert.cond_tokens = lambda *a: seen.__setitem__("tok", orig(*a)) or seen["tok"]
    expert.fm_loss(kv, pad, torch.zeros(s.shape[0], D, NC + NG), torch.ones(s.shape[0], D), s, q, closed, dur)
    expert.cond_tokens = orig
    for h in (h1, h2):
        h.remove()
    return seen


def test_noise_and_null_in_training_only_and_on_both_routes():
    B = 256
    kv, pad = prefix(B)
    s, q, closed, dur = inputs(B)
    e = ActionExpert(CFG, NC, NG, horizon=D, conditioning="ngm")
    e.sigma_delta.copy_(torch.tensor([0.5, 1.0, 2.0]))
    clean = (q - s[:, :NC]) / e.sigma_delta

    e.train()
    seen = _routes_seen(e, kv, pad, s, q, closed, dur)
    deep = seen["deep"]
    null = torch.all(deep == e.ngm.null_goal.detach(), dim=1)
    assert 0.05 < null.float().mean() < 0.3  # p = 0.15
    delta_deep = deep[~null, :NC]
    noise = delta_deep - clean[~null]
    assert 0.6 < noise.std() < 0.8  # σ_c = 0.7 in the Δ̂ domain
    # The suffix endpoint is the SAME perturbed goal: s + σ_Δ·Δ̂_noisy ...
    q_suffix_in = seen["q_suffix"][0][~null]
    assert torch.allclose(q_suffix_in, s[~null, :NC] + e.sigma_delta * delta_deep, atol=1e-5)
    # ... and dropped goals are the learned null token on the suffix route too.
    tok = seen["tok"]
    assert torch.equal(tok[null, 1], (e.null_q + e.type_embed[1]).detach().expand(int(null.sum()), -1))
    assert torch.equal(tok[null, 2], (e.null_g + e.type_embed[2]).detach().expand(int(null.sum()), -1))
    assert not torch.any(torch.all(tok[~null, 1] == (e.null_q + e.type_embed[1]).detach(), dim=1))

    e.eval()  # inference: the clean goal, no null
    seen = _routes_seen(e, kv, pad, s, q, closed, dur)
    assert torch.allclose(seen["deep"][:, :NC], clean, atol=1e-6)
    assert torch.allclose(seen["q_suffix"][0], q, atol=1e-6)


@pytest.mark.parametrize("mode", ["suffix", "naive"])
def test_suffix_and_naive_see_the_clean_goal_in_training(mode):
    B = 64
    kv, pad = prefix(B)
    s, q, closed, dur = inputs(B)
    e = ActionExpert(CFG, NC, NG, horizon=D, conditioning=mode).train()
    seen = {}
    e.goal_in.register_forward_hook(lambda m, i, o: seen.__setitem__("suffix", i[0].clone()))
    if mode == "naive":
        e.ngm.fc1.register_forward_hook(lambda m, i, o: seen.__setitem__("deep", i[0].clone()))
    e.fm_loss(kv, pad, torch.zeros(B, D, NC + NG), torch.ones(B, D), s, q, closed, dur)
    assert torch.allclose(seen["suffix"], q, atol=1e-6)
    if mode == "naive":
        assert torch.allclose(seen["deep"][:, :NC], (q - s[:, :NC]) / e.sigma_delta, atol=1e-6)
