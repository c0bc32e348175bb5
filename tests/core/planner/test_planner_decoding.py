"""Planner decoders: cached == uncached, block-causal visibility, zero-init query, pass counts, learning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wayvla_core.models.configs import get_config
from wayvla_core.models.planner import PlannerModel
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer
from wayvla_core.types import Observation, Waypoint

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


def make_model(profile: str, seed: int = 0) -> PlannerModel:
    cfg = get_config("tiny", profile)
    p = get_profile(profile)
    tok = WaypointTokenizer(p, NormStats(-np.ones(p.n_config), np.ones(p.n_config)), cfg.backbone.vocab_size)
    torch.manual_seed(seed)
    return PlannerModel(cfg, tok).eval()


def make_obs(model: PlannerModel, seed: int, text: str) -> Observation:
    rng = np.random.default_rng(seed)
    p = model.profile
    imgs = {c: rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for c in model.cfg.cameras}
    state = np.concatenate([rng.uniform(-0.8, 0.8, p.n_config), np.full(p.n_gripper, 0.085)])
    return Observation(images=imgs, state=state, instruction=text)


def random_plan(model: PlannerModel, rng: np.random.Generator, n_wp: int, ends: bool) -> list[int]:
    p = model.profile
    wps = [
        Waypoint(rng.uniform(-0.9, 0.9, p.n_config), rng.random(p.n_gripper) < 0.5, int(rng.integers(1, 33)))
        for _ in range(n_wp)
    ]
    return model.tok.encode_plan(wps, ends)


@pytest.mark.parametrize("profile", ["dual_arm", "libero"])
def test_token_ar_cached_equals_uncached(profile):
    m = make_model(profile)
    x = m.prepare([make_obs(m, 0, "go"), make_obs(m, 1, "put the banana on the shelf")])
    assert x.text_pad[0].sum() > x.text_pad[1].sum()  # different padding inside the prefix
    r = m.decode_token_ar(x, max_blocks=3, keep_logits=True)
    seq = r.raw_ids
    h = m.token_ar_hidden(x, seq, torch.zeros_like(seq, dtype=torch.bool))
    value_t = [t for t in range(seq.shape[1]) if m.value_slot[t % m.L]]
    assert len(value_t) == len(r.logits) == 3 * m.profile.value_slots_per_block
    full = m.backbone.logits(h[:, [t - 1 for t in value_t]])  # position t - 1 predicts token t
    cached = torch.stack(r.logits, 1)
    assert torch.allclose(cached, full, atol=1e-4), (cached - full).abs().max()
    # the decoded tokens are the slot-masked argmax of those logits, so the plan is well-formed
    for k, t in enumerate(value_t):
        assert torch.equal((full[:, k] + m.slot_bias[t % m.L]).argmax(-1), seq[:, t])


@pytest.mark.parametrize("profile", ["dual_arm", "libero"])
def test_block_ar_cached_equals_uncached(profile):
    m = make_model(profile)
    x = m.prepare([make_obs(m, 2, "open the drawer"), make_obs(m, 3, "stack the red block on the blue one")])
    r = m.decode_block_ar(x, max_blocks=4, keep_logits=True)
    seq = r.raw_ids
    K = seq.shape[1] // m.L
    h = m.block_ar_hidden(x, seq, torch.zeros_like(seq, dtype=torch.bool))
    vp = torch.tensor(m.value_pos)
    full = torch.stack([m.backbone.logits(h[:, k * m.L + vp]) for k in range(K)], 1)  # [B, K, slots, V]
    cached = torch.stack(r.logits, 1)
    assert cached.shape == full.shape and torch.allclose(cached, full, atol=1e-4), (cached - full).abs().max()
    assert r.passes == 1 + K
    chosen = (full + m.slot_bias[vp]).argmax(-1)  # slot-masked argmax of the full-vocabulary logits
    assert torch.equal(chosen, seq.reshape(2, K, m.L)[:, :, vp])


def test_block_causal_visibility():
    """Changing plan block k (the input of block k + 1) changes outputs of blocks >= k + 1 only, all slots."""
    m = make_model("libero")
    x = m.prepare([make_obs(m, 4, "go")])
    rng = np.random.default_rng(0)
    ids, pad = m.targets([random_plan(m, rng, 4, ends=False)])
    h0 = m.block_ar_hidden(x, ids, pad)
    ids2 = ids.clone()
    ids2[0, 2 * m.L + 3] = m.tok.base + (int(ids[0, 2 * m.L + 3]) - m.tok.base + 150) % 300  # a value in block 2
    h1 = m.block_ar_hidden(x, ids2, pad)
    diff = (h1 - h0).abs().amax(-1)[0].reshape(4, m.L)  # [block, slot]
    assert torch.all(diff[:3] < 1e-6)  # blocks 0..2 (inputs: query, blocks 0, 1) do not see block 2
    assert torch.all(diff[3] > 1e-6)  # every slot of block 3 (whose input is block 2) sees all of it


def test_first_query_is_zero_initialized():
    m = make_model("dual_arm")
    x = m.prepare([make_obs(m, 5, "wave")])
    rng = np.random.default_rng(1)
    ids, pad = m.targets([random_plan(m, rng, 2, ends=True)])
    h0 = m.block_ar_hidden(x, ids, pad)
    with torch.no_grad():
        m.first_query.normal_(0.0, 5.0)  # any query value: at init the output ignores it
    assert torch.equal(m.block_ar_hidden(x, ids, pad), h0)
    assert m.decode_block_ar(x).ids == m.decode_block_ar(x).ids
    with torch.no_grad():
        m.first_query_gate.fill_(0.5)  # once the gate has moved, the query matters
    assert not torch.allclose(m.block_ar_hidden(x, ids, pad), h0)


def test_pass_counts_follow_the_plan_length():
    m = make_model("dual_arm", seed=3)
    x = m.prepare([make_obs(m, 6, "x")])
    for dec, per_block in (("token_ar", m.profile.value_slots_per_block), ("block_ar", 1)):
        r = m.decode(x, dec)
        K = len(r.ids[0]) // m.L
        assert r.passes == 1 + K * per_block == len(r.pass_times_s)
        assert K == 7 or r.plans[0].ends
        assert r.plans[0].backbone_passes == r.passes and r.plans[0].decoder == dec


def test_sampling_with_temperature_is_valid_and_seeded():
    m = make_model("libero")
    x = m.prepare([make_obs(m, 7, "y")])
    g = torch.Generator().manual_seed(0)
    a = m.decode(x, "block_ar", temperature=1.0, generator=g)
    b = m.decode(x, "block_ar", temperature=1.0, generator=torch.Generator().manual_seed(0))
    assert a.ids == b.ids
    for wp in a.plans[0].waypoints:  # slot-constrained: parses into valid waypoints
        assert 1 <= wp.duration <= 32 and wp.q.shape == (6,)


def test_median_bins_take_the_middle_of_a_spread_distribution_not_its_peak():
    from wayvla_core.models.planner import median_bin

    # 40 % on bin 2, the other 60 % spread over bins 5..7: the mode is 2, the median 5 (cdf 0.4 -> 0.6)
    p = torch.tensor([0.0, 0.0, 0.4, 0.0, 0.0, 0.2, 0.2, 0.2, 0.0])
    logits = torch.log(p.clamp(min=1e-12))
    assert int(logits.argmax()) == 2 and int(median_bin(logits)) == 5
    assert int(median_bin(torch.log(torch.tensor([0.1, 0.8, 0.1])))) == 1  # a peaked one: the same bin


def test_median_value_bins_pick_each_value_slots_median_and_both_decoders_take_them():
    from wayvla_core.models.planner import median_bin

    m = make_model("dual_arm")
    with torch.no_grad():  # flatten the value slots' distributions, where the median and the mode part ways
        m.backbone.embed_tokens.weight[m.head_value] *= 0.05
    x = m.prepare([make_obs(m, 3, "put it back")])
    r = m.decode(x, "block_ar", max_blocks=2, allow_end=False, keep_logits=True, value_bins="median")
    slots = torch.tensor(m.readout["value"])
    kept = [j for j, i in enumerate(m.value_pos) if i in m.readout["value"]]  # value slots among the kept rows
    for k, lg in enumerate(r.logits):
        want = m.head_value[median_bin(lg[0, kept][:, m.head_value].float())]
        assert torch.equal(r.raw_ids[0, k * m.L + slots], want)
    mode = m.decode(x, "block_ar", max_blocks=2, allow_end=False)
    assert not torch.equal(mode.raw_ids, r.raw_ids)
    tok = [m.decode(x, "token_ar", max_blocks=1, allow_end=False, value_bins=v).raw_ids for v in ("mode", "median")]
    assert not torch.equal(*tok)
    with pytest.raises(ValueError, match="value_bins must be one of"):
        m.decode(x, "block_ar", value_bins="mean")


def test_bad_inputs_are_named():
    m = make_model("dual_arm")
    o = make_obs(m, 0, "z")
    del o.images["left_wrist"]
    with pytest.raises(ValueError, match="left_wrist"):
        m.prepare([o])
    with pytest.raises(ValueError, match="decoder must be"):
        m.decode(m.prepare([make_obs(m, 0, "z")]), "beam")
    with pytest.raises(ValueError, match="whole blocks"):
        m.targets([[1, 2, 3]])


@pytest.mark.parametrize("profile", ["dual_arm", "libero"])
def test_teacher_forcing_learns_and_both_decoders_reproduce_plans(profile):
    """One model, both losses on the same targets: CE falls and both decoders reproduce the training plans,
    a max-length plan with exactly 1 + 7 x value_slots (Token-AR) and 8 (Block-AR) passes."""
    m = make_model(profile, seed=1).train()
    rng = np.random.default_rng(2)
    plans = [random_plan(m, rng, 7, ends=False), random_plan(m, rng, 2, ends=True)]
    obs = [make_obs(m, 10, "pick up the pepper"), make_obs(m, 11, "place the banana")]
    x = m.prepare(obs)
    ids, pad = m.targets(plans)
    opt = torch.optim.AdamW(m.parameters(), lr=5e-3, weight_decay=0.0)
    first = None
    for step in range(200):
        losses = {d: m.loss(x, ids, pad, d) for d in ("token_ar", "block_ar")}
        loss = losses["token_ar"] + losses["block_ar"]
        if first is None:
            first = {d: float(v.detach()) for d, v in losses.items()}
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step > 40 and max(float(v.detach()) for v in losses.values()) < 0.005:
            break
    m.eval()
    last = {d: float(m.loss(x, ids, pad, d)) for d in ("token_ar", "block_ar")}
    for d in last:
        assert last[d] < 0.05 * first[d], (first, last)
    p = m.profile
    for dec, max_passes in (("token_ar", p.token_ar_max_passes), ("block_ar", p.block_ar_max_passes)):
        r = m.decode(x, dec)
        assert r.ids == plans, dec
        long_passes = m.decode(m.prepare(obs[:1]), dec).passes
        assert long_passes == max_passes == {"token_ar": {"dual_arm": 120, "libero": 57}[profile], "block_ar": 8}[dec]
        short = m.decode(m.prepare(obs[1:]), dec)
        assert short.plans[0].ends and len(short.plans[0].waypoints) == 2
        assert short.passes == 1 + 3 * (p.value_slots_per_block if dec == "token_ar" else 1)


@pytest.mark.parametrize("profile", ["dual_arm", "libero"])
def test_fixed_horizon_decoding_takes_the_max_pass_counts(profile):
    m = make_model(profile, seed=4)
    x = m.prepare([make_obs(m, 8, "lift")])
    want = {"dual_arm": (120, 8), "libero": (57, 8)}[profile]
    for dec, n in zip(("token_ar", "block_ar"), want, strict=True):
        r = m.decode(x, dec, allow_end=False)
        assert r.passes == n and len(r.plans[0].waypoints) == 7 and not r.plans[0].ends
        assert r.prefix is not None and r.prefix.kv[0][0].shape[2] == r.prefix.pad.shape[1]


def test_a_sample_decodes_the_same_alone_and_in_a_padded_batch():
    m = make_model("dual_arm", seed=5)
    a, b = make_obs(m, 9, "go"), make_obs(m, 10, "put the pepper in the box")
    for dec in ("token_ar", "block_ar"):
        alone = m.decode(m.prepare([a]), dec, max_blocks=2, keep_logits=True)
        both = m.decode(m.prepare([a, b]), dec, max_blocks=2, keep_logits=True)
        assert both.ids[0] == alone.ids[0]
        assert torch.allclose(torch.stack(both.logits)[:, 0], torch.stack(alone.logits)[:, 0], atol=1e-4)


def test_the_loss_reads_the_given_teacher_forced_inputs():
    """Perturbed inputs (plan noise) change the loss of the same targets; the inputs must match their shape."""
    from wayvla_core.policy import random_init

    model = random_init("tiny", "dual_arm")
    pm = model.planner
    obs = Observation({c: np.zeros((56, 56, 3), np.uint8) for c in model.cfg.cameras},
                      np.zeros(model.profile.action_dim), "pick up the pepper")
    x = pm.prepare([obs])
    ids = torch.as_tensor(pm.decode_block_ar(x, max_blocks=3, allow_end=False).raw_ids)
    pad = torch.zeros_like(ids, dtype=torch.bool)
    moved = ids.clone()
    moved[:, 1:8] = torch.clamp(moved[:, 1:8] + 5, max=int(pm.tok.base) + 299)
    for decoder in ("block_ar", "token_ar"):
        same = pm.loss(x, ids, pad, decoder, input_ids=ids)
        assert torch.allclose(same, pm.loss(x, ids, pad, decoder))
        assert not torch.allclose(same, pm.loss(x, ids, pad, decoder, input_ids=moved))
    with pytest.raises(ValueError, match="input_ids"):
        pm.loss(x, ids, pad, "block_ar", input_ids=ids[:, :-1])
