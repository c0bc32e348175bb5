"""Faithfulness metrics on synthetic executors with known sensitivities (no model, no sim)."""

from __future__ import annotations

import numpy as np
import pytest

from wayvla_core.metrics import (
    FrozenSegment,
    executed_rms,
    faithfulness,
    retention,
    success_summary,
    swap_partners,
    utility,
)
from wayvla_core.types import Waypoint

D, A, NC = 32, 16, 14
SIGMA = 0.1  # noise scale of the synthetic executors


def segments(n: int = 6) -> list[FrozenSegment]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        s = rng.uniform(-1, 1, A)
        q = s[:NC] + (i + 1) * 0.05  # endpoint offset grows with i: |q - s| = 0.05 (i + 1) per joint
        img = np.full((8, 8, 3), 10 * i, np.uint8)
        out.append(FrozenSegment({"external": img, "left_wrist": img.copy()}, "task", s,
                                 Waypoint(q, np.zeros(2, bool), 10 + i), episode=f"ep{i % 3}", step=i))
    return out


def noises(n: int) -> tuple[np.ndarray, np.ndarray]:
    # ε' − ε = 1 everywhere: the noise baseline of an executor adding σ·ε is exactly σ
    eps = np.random.default_rng(1).normal(size=(n, D, A))
    return eps, eps + 1.0


def ignores_waypoint(seg, wp, images, eps):
    return np.tile(seg.state, (D, 1)) + float(images["external"].mean()) / 100 + SIGMA * eps


def copies_endpoint(seg, wp, images, eps):
    a = np.tile(seg.state, (D, 1))
    a[:, :NC] = wp.q  # the whole chunk sits on the endpoint (and moves with it, one for one)
    return a + SIGMA * eps


def test_rms_uses_executed_steps_mask_dims_and_scale():
    a, b = np.zeros((D, A)), np.zeros((D, A))
    b[:5] = 2.0
    b[5:] = 100.0  # past d = 5: not executed, must not count
    assert executed_rms(a, b, 5) == pytest.approx(2.0)
    mask = np.arange(D) < 3
    b2 = b.copy()
    b2[3:5] = 50.0  # outside the action mask
    assert executed_rms(a, b2, 5, action_mask=mask) == pytest.approx(2.0)
    dims = np.arange(A) < 4
    b3 = np.zeros((D, A))
    b3[:, :4] = 3.0
    assert executed_rms(a, b3, D, dims=dims) == pytest.approx(3.0)
    assert executed_rms(a, b3, D, dims=dims, scale=np.full(A, 3.0)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="executed steps"):
        executed_rms(a, b, 0)


def test_executor_that_ignores_the_waypoint_has_zero_sensitivity():
    segs = segments()
    eps, eps2 = noises(len(segs))
    f = faithfulness(ignores_waypoint, segs, eps, eps2, "external", D)
    assert f.B == pytest.approx(SIGMA)
    assert f.S_endpoint == 0.0 and f.S_duration == 0.0
    # the image term: the partner's mean brightness differs, so S_image > 0 and equals the known shift
    partners = swap_partners(segs)
    shifts = [abs(10 * partners[i] - 10 * i) / 100 for i in range(len(segs))]
    assert f.S_image == pytest.approx(np.median(shifts))


def test_executor_that_copies_the_endpoint_has_the_known_ratio():
    segs = segments()
    eps, eps2 = noises(len(segs))
    f = faithfulness(copies_endpoint, segs, eps, eps2, "external", D)
    # erasure moves the 14 config dims by 0.05 (i + 1); RMS over all 16 dims = 0.05 (i + 1) sqrt(14/16)
    expected = np.median([0.05 * (i + 1) * np.sqrt(NC / A) for i in range(len(segs))]) / SIGMA
    assert f.S_endpoint == pytest.approx(expected)
    assert f.S_duration == 0.0 and f.S_image == 0.0
    assert f.per_segment["endpoint"][0] < f.per_segment["endpoint"][-1]


def test_duration_sensitivity_and_retention():
    def time_scaled(seg, wp, images, eps):  # a ramp s -> q reached at step d: d + 4 slows it down
        k = np.minimum(np.arange(1, D + 1) / wp.duration, 1.0)[:, None]
        a = np.tile(seg.state, (D, 1))
        a[:, :NC] = seg.state[:NC] + k * (wp.q - seg.state[:NC])
        return a + SIGMA * eps

    segs = segments()
    eps, eps2 = noises(len(segs))
    f = faithfulness(time_scaled, segs, eps, eps2, "external", D)
    assert f.S_duration > 0 and f.S_endpoint > f.S_duration
    assert retention(0.27, 0.33) == pytest.approx(0.27 / 0.33)
    assert np.isnan(retention(0.1, 0.0))


def test_swap_partners_prefer_another_episode():
    segs = segments(6)
    for i, j in enumerate(swap_partners(segs)):
        assert j != i and segs[j].episode != segs[i].episode


def test_success_summary_and_paired_utility():
    intact = [{"task": "t", "seed": s, "success": s < 8, "failure": None if s < 8 else "timeout"} for s in range(10)]
    erased = [{"task": "t", "seed": s, "success": s < 5, "failure": None if s < 5 else "timeout"} for s in range(10)]
    summ = success_summary(intact)
    assert summ["success_rate"] == 0.8 and summ["failures"] == {"timeout": 2}
    lo, hi = summ["success_ci95"]
    assert lo < 0.8 < hi
    u = utility(intact, erased)
    assert u["U_pp"] == pytest.approx(30.0) and u["lost"] == 3 and u["gained"] == 0
    with pytest.raises(ValueError, match="same"):
        utility(intact, erased[:5])
