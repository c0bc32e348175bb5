"""Robot profiles and the 338-id waypoint tokenizer: layout, round trips, end/state codes, slot masks."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer
from wayvla_core.types import Waypoint


def test_profile_layouts_match_paper():
    dual, libero = get_profile("dual_arm"), get_profile("libero")
    assert dual.config_names[0] == "left_joint_1" and dual.config_names[-1] == "right_joint_7"
    assert dual.gripper_names == ("left_gripper", "right_gripper")
    assert (dual.n_config, dual.n_gripper, dual.action_dim) == (14, 2, 16)
    assert (dual.block_len, dual.token_ar_max_passes, dual.block_ar_max_passes) == (19, 120, 8)
    assert (libero.block_len, libero.token_ar_max_passes, libero.block_ar_max_passes) == (10, 57, 8)
    assert (dual.control_hz, dual.eta, libero.control_hz, libero.eta) == (30.0, 0.015, 20.0, 0.008)
    np.testing.assert_array_equal(dual.gripper_closed(np.array([0.0, 0.042, 0.043, 0.085])), [1, 1, 0, 0])


def test_unknown_profile_is_a_clear_error():
    with pytest.raises(ValueError, match="known profiles: dual_arm, libero"):
        get_profile("ur5")


def test_limits():
    if importlib.util.find_spec("wayvla_core.robots.dual_ar5_5") is None:
        with pytest.raises(RuntimeError, match="cannot be imported"):
            get_profile("dual_arm").limits()
    else:
        lim = get_profile("dual_arm").limits()
        for a in (lim.position_lo, lim.position_hi, lim.velocity, lim.acceleration, lim.jerk):
            assert a.shape == (16,) and np.all(np.isfinite(a))
        assert np.all(lim.position_hi > lim.position_lo) and np.all(lim.velocity > 0)
        assert lim.position_hi[-1] == pytest.approx(0.085)
    with pytest.raises(ValueError, match="no robot description"):
        get_profile("libero").limits()


def _tok(profile="dual_arm", seed=0, vocab=257152):
    p = get_profile(profile)
    rng = np.random.default_rng(seed)
    data = rng.uniform(-2, 2, size=(2000, p.n_config)) * np.linspace(0.2, 1.5, p.n_config)
    return p, WaypointTokenizer(p, NormStats.from_data(data), vocab_size=vocab), rng, data


def test_reserved_id_layout():
    p, tok, _, _ = _tok(vocab=1000)
    base = 1000 - 338
    assert tok.base == base and tok.WP_ID == base + 336 and tok.DUR_ID == base + 337
    assert tok.family_ids("value")[[0, -1]].tolist() == [base, base + 299]
    assert tok.family_ids("gripper").tolist() == [base + 300, base + 301]
    assert tok.family_ids("duration")[[0, -1]].tolist() == [base + 302, base + 335]
    all_ids = np.concatenate([tok.family_ids(f) for f in ("wp", "value", "gripper", "dur", "duration")])
    assert sorted(all_ids.tolist()) == list(range(base, 1000))  # the 338 tail ids, each exactly once


@pytest.mark.parametrize("profile", ["dual_arm", "libero"])
def test_block_round_trip_within_quantization_bound(profile):
    p, tok, rng, data = _tok(profile)
    bound = tok.quantization_error_bound()
    np.testing.assert_allclose(bound, (tok.stats.q99 - tok.stats.q01 + 1e-6) / 600)
    inside = (data >= tok.stats.q01) & (data <= tok.stats.q99)
    for i in range(50):
        q = data[i]
        wp = Waypoint(q=q, gripper_closed=rng.random(p.n_gripper) < 0.5, duration=int(rng.integers(1, 33)))
        ids = tok.encode_block(wp)
        assert len(ids) == p.block_len and ids[0] == tok.WP_ID and ids[-2] == tok.DUR_ID
        out = tok.decode_block(ids)
        assert out.duration == wp.duration
        np.testing.assert_array_equal(out.gripper_closed, wp.gripper_closed)
        err = np.abs(out.q - q)
        assert np.all(err[inside[i]] <= bound[inside[i]] + 1e-12)
        assert tok.encode_block(out) == ids  # decoded bin centres re-encode to the same ids


def test_outliers_clip_to_edge_bins():
    p, tok, _, _ = _tok()
    q = tok.stats.q99 + 10.0
    out = tok.decode_block(tok.encode_block(Waypoint(q, np.zeros(2, bool), 5)))
    assert np.all(out.q <= tok.stats.q99) and np.all(out.q > tok.stats.q99 - 2 * tok.quantization_error_bound())


def test_quantile_stats_ignore_outliers():
    x = np.random.default_rng(1).normal(size=(1000, 3))
    x[0] = 1e6
    s = NormStats.from_data(x)
    assert np.all(s.q99 < 4)
    s2 = NormStats.from_dict(s.to_dict())
    np.testing.assert_array_equal(s2.q01, s.q01)
    y = s.normalize(x)
    assert y.min() >= -1 and y.max() <= 1
    mid = x[1:10]
    np.testing.assert_allclose(s.unnormalize(s.normalize(np.clip(mid, s.q01, s.q99))), np.clip(mid, s.q01, s.q99))
    with pytest.raises(ValueError, match="q01"):
        NormStats.from_dict({"q99": [1.0]})


def test_plan_with_end_block_and_state_code():
    p, tok, rng, data = _tok()
    wps = [Waypoint(data[i], np.array([i % 2 == 0, False]), i + 3) for i in range(3)]
    ids = tok.encode_plan(wps, ends=True)
    assert len(ids) == 4 * p.block_len
    end = ids[3 * p.block_len :]
    assert end[-1] == tok.duration_ids[0] and end[:-1] == tok.encode_block(wps[-1])[:-1]  # repeats last values
    out, ends = tok.decode_plan(ids)
    assert ends and [w.duration for w in out] == [3, 4, 5]
    out, ends = tok.decode_plan(tok.encode_plan(wps, ends=False))
    assert not ends and len(out) == 3
    # An ended plan with no executable waypoint repeats the current state.
    cur = Waypoint(data[9], np.array([True, True]), 1)
    only_end = tok.encode_plan([], ends=True, current=cur)
    assert tok.decode_block(only_end) is None and only_end[:-1] == tok.encode_block(cur)[:-1]
    with pytest.raises(ValueError, match="needs `current`"):
        tok.encode_plan([], ends=True)
    # State block: same bins, code 33; decoding it clamps to 32.
    state = np.concatenate([data[5], [0.0, 0.085]])
    sb = tok.state_block(state, p.gripper_closed(state[14:]))
    assert sb[-1] == tok.duration_ids[33] and sb[1:15] == tok.encode_block(Waypoint(data[5], [1, 0], 1))[1:15]
    assert tok.decode_block(sb).duration == 32
    np.testing.assert_array_equal(tok.decode_block(sb).gripper_closed, [True, False])


def test_bad_input_errors():
    p, tok, _, data = _tok()
    with pytest.raises(ValueError, match="duration must be in 1..32"):
        tok.encode_block(Waypoint(data[0], np.zeros(2, bool), 0))
    with pytest.raises(ValueError, match="needs 14"):
        tok.encode_block(Waypoint(data[0][:6], np.zeros(2, bool), 4))
    ids = tok.encode_block(Waypoint(data[0], np.zeros(2, bool), 4))
    bad = list(ids)
    bad[3] = tok.gripper_open_id
    with pytest.raises(ValueError, match="position 3 expects a 'value' token"):
        tok.decode_block(bad)
    with pytest.raises(ValueError, match="not a multiple"):
        tok.decode_plan(ids[:-1])
    with pytest.raises(ValueError, match="needs 14 \\(configuration\\) or 16"):
        WaypointTokenizer(p, NormStats(np.zeros(3), np.ones(3)))


def test_slot_masks_select_exactly_each_family():
    p, tok, _, _ = _tok("libero", vocab=2000)
    fam = tok.slot_families()
    assert fam == ["wp"] + ["value"] * 6 + ["gripper", "dur", "duration"]
    masks = tok.family_masks()
    assert masks.shape == (10, 2000) and masks.dtype == bool
    assert masks.sum(1).tolist() == [1] + [300] * 6 + [2, 1, 34]
    assert not masks[:, : tok.base].any()  # never a text token
    for i in range(p.block_len):
        np.testing.assert_array_equal(np.flatnonzero(tok.slot_mask(i)), np.sort(tok.family_ids(fam[i])))
    # Masking random logits and taking argmax per slot always gives a decodable block.
    rng = np.random.default_rng(0)
    for _ in range(20):
        logits = rng.normal(size=(10, 2000))
        ids = np.where(masks, logits, -np.inf).argmax(1)
        wp = tok.decode_block(ids)
        assert wp is None or 1 <= wp.duration <= 32
    with pytest.raises(ValueError, match="position must be in 0..9"):
        tok.slot_mask(10)


def test_tokenizer_checkpoint_dict_round_trip():
    import json

    p, tok, _, data = _tok(vocab=5000)
    tok2 = WaypointTokenizer.from_dict(json.loads(json.dumps(tok.to_dict())))
    wp = Waypoint(data[3], np.array([True, False]), 9)
    assert tok2.profile is p and tok2.vocab_size == 5000 and tok2.encode_block(wp) == tok.encode_block(wp)
    with pytest.raises(ValueError, match="lacks"):
        WaypointTokenizer.from_dict({"profile": "dual_arm"})
