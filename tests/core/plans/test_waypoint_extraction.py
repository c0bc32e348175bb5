"""AWE extraction: known piecewise-linear answers, forced gripper keyframes, the D cap, minimality."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from wayvla_core.waypoints import (
    extract_waypoints,
    forced_keyframes,
    gaps,
    max_segment_error,
    segment_stats,
    waypoints_from_episode,
)


def piecewise_linear(knots: list[int], values: np.ndarray) -> np.ndarray:
    """Trajectory through values[i] at frame knots[i], linear in between."""
    t = np.arange(knots[-1] + 1)
    return np.stack([np.interp(t, knots, values[:, j]) for j in range(values.shape[1])], axis=1)


def test_recovers_known_corners():
    rng = np.random.default_rng(0)
    knots = [0, 9, 20, 26, 40]
    x = piecewise_linear(knots, rng.normal(size=(5, 14)))
    np.testing.assert_array_equal(extract_waypoints(x, None, eta=1e-9), knots[1:])
    # Small noise under eta does not add waypoints.
    noisy = x + rng.uniform(-1, 1, size=x.shape) * 1e-4
    np.testing.assert_array_equal(extract_waypoints(noisy, None, eta=0.005), knots[1:])


def test_error_is_max_l2_over_frames():
    # One interior frame off the line by (0.03, 0.04): L2 = 0.05, per-dimension max would be 0.04.
    x = np.zeros((3, 2))
    x[1] = [0.03, 0.04]
    assert max_segment_error(x, [2]) == pytest.approx(0.05)
    np.testing.assert_array_equal(extract_waypoints(x, None, eta=0.049), [1, 2])
    np.testing.assert_array_equal(extract_waypoints(x, None, eta=0.051), [2])


def test_straight_line_is_capped_at_D():
    x = np.linspace(0, 1, 101)[:, None] * np.ones((1, 3))
    frames = extract_waypoints(x, None, eta=0.01, max_duration=32)
    g = gaps(frames)
    assert g.max() <= 32 and g.min() >= 1 and frames[-1] == 100
    assert len(frames) == 4  # ceil(100 / 32): the fewest segments allowed by the cap


def test_forced_gripper_keyframes_on_either_arm():
    x = np.linspace(0, 1, 60)[:, None] * np.ones((1, 14))  # no geometric reason for any waypoint
    g = np.zeros((60, 2), bool)
    g[17:40, 0] = True  # left closes between 16 and 17, opens between 39 and 40
    g[25:, 1] = True  # right closes between 24 and 25
    np.testing.assert_array_equal(forced_keyframes(g), [16, 24, 39])
    frames = extract_waypoints(x, g, eta=0.1)
    assert set([16, 24, 39]) <= set(frames.tolist()) and frames[-1] == 59
    # The gripper is constant over every segment (s, e] and equals the waypoint's g.
    wps = waypoints_from_episode(x, g, eta=0.1)
    bounds = np.concatenate([[0], frames])
    for wp, s, e in zip(wps, bounds[:-1], bounds[1:], strict=True):
        assert wp.duration == e - s
        assert np.all(g[s + 1 : e + 1] == wp.gripper_closed)
        np.testing.assert_array_equal(wp.q, x[e])


def test_random_walks_respect_all_constraints():
    rng = np.random.default_rng(3)
    for _ in range(5):
        N = int(rng.integers(50, 300))
        x = np.cumsum(rng.normal(scale=0.01, size=(N, 14)), axis=0)
        g = np.cumsum(rng.random((N, 2)) < 0.02, axis=0) % 2 == 1
        frames = extract_waypoints(x, g, eta=0.015, max_duration=32)
        assert np.all(np.diff(frames) > 0) and frames[0] > 0 and frames[-1] == N - 1
        assert 1 <= gaps(frames).min() and gaps(frames).max() <= 32
        assert max_segment_error(x, frames) <= 0.015
        assert set(forced_keyframes(g).tolist()) <= set(frames.tolist())


def brute_force_min(x, g, eta, D):
    N = len(x)
    forced = set(forced_keyframes(g).tolist())
    interior = [t for t in range(1, N - 1) if t not in forced]
    for k in range(len(interior) + 1):
        for extra in itertools.combinations(interior, k):
            frames = sorted(forced | set(extra) | {N - 1})
            if gaps(np.array(frames)).max() <= D and max_segment_error(x, frames) <= eta:
                return len(frames)
    raise AssertionError("unreachable: gaps of one are always feasible")


@pytest.mark.parametrize("seed", range(12))
def test_minimal_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    N = int(rng.integers(4, 12))
    x = np.cumsum(rng.normal(scale=0.02, size=(N, 3)), axis=0)
    g = np.cumsum(rng.random((N, 2)) < 0.1, axis=0) % 2 == 1
    D = int(rng.integers(2, 6))
    eta = float(rng.uniform(0.005, 0.04))
    frames = extract_waypoints(x, g, eta, max_duration=D)
    assert gaps(frames).max() <= D and max_segment_error(x, frames) <= eta
    assert len(frames) == brute_force_min(x, g, eta, D)


def test_segment_stats_table_rows():
    st = segment_stats([np.array([32, 5, 12]), np.array([12, 7])], max_duration=32)
    assert (st.n_episodes, st.n_segments, st.p50, st.longest) == (2, 5, 12, 32)
    assert st.share_at_cap == pytest.approx(0.2) and st.waypoints_per_episode_mean == 2.5
    assert dict(st.rows())["segments at the cap D=32"] == "20.0%"
    with pytest.raises(ValueError, match="at least one"):
        segment_stats([])


def test_bad_input():
    with pytest.raises(ValueError, match="N >= 2"):
        extract_waypoints(np.zeros((1, 3)), None, 0.01)
    with pytest.raises(ValueError, match="frames"):
        extract_waypoints(np.zeros((5, 3)), np.zeros((4, 1), bool), 0.01)
    with pytest.raises(ValueError, match="non-finite"):
        extract_waypoints(np.full((5, 3), np.nan), None, 0.01)


def test_fast_segment_errors_match_the_definition():
    from wayvla_core.waypoints import segment_errors

    rng = np.random.default_rng(5)
    x = np.cumsum(rng.normal(scale=0.05, size=(80, 14)), axis=0)
    err = segment_errors(x, 32)
    for s in range(0, 79, 3):
        for L in range(1, 33):
            if s + L > 79:
                assert np.isinf(err[L - 1, s])
            else:
                assert err[L - 1, s] == pytest.approx(max_segment_error(x[s : s + L + 1], [L]), abs=1e-7)
