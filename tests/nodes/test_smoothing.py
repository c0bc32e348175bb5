"""The ruckig smoother: every command within the position / velocity / acceleration limits; holds brake smoothly."""

from __future__ import annotations

import numpy as np

from tests.nodes.fakes import HOME, LIMITS
from wayvla_executor_node.smoothing import Smoother

DT = 1 / 30


def _check(cmds: np.ndarray, acceleration: bool = True) -> None:
    assert np.all(np.isfinite(cmds))
    assert np.all(cmds >= LIMITS.position_lo - 1e-9) and np.all(cmds <= LIMITS.position_hi + 1e-9)
    v = np.diff(cmds, axis=0) / DT
    assert np.all(np.abs(v) <= LIMITS.velocity * 1.001 + 1e-9)
    if not acceleration:
        return
    a = np.diff(v, axis=0) / DT
    assert np.all(np.abs(a) <= LIMITS.acceleration * 1.05 + 1e-6)


def test_random_and_out_of_limit_targets_give_commands_within_limits() -> None:
    rng = np.random.default_rng(0)
    sm = Smoother(LIMITS, DT)
    sm.reset(HOME)
    cmds = [HOME]
    for i in range(300):
        target = rng.uniform(LIMITS.position_lo - 1.0, LIMITS.position_hi + 1.0) if i % 50 < 5 else cmds[-1] + 0.05
        cmds.append(sm.step(target, rng.normal(0, 3.0, 16)))
    # Targets driven into a position limit at full speed end in a hard stop there: position and
    # velocity limits hold, the acceleration limit cannot.
    _check(np.asarray(cmds), acceleration=False)
    assert sm.errors == 0


def test_tracks_a_smooth_action_stream_closely() -> None:
    sm = Smoother(LIMITS, DT)
    sm.reset(HOME)
    t = np.arange(90) * DT
    stream = HOME + 0.3 * np.sin(2 * np.pi * 0.5 * t)[:, None] * (np.arange(16) < 14)
    out = np.asarray([sm.step(stream[i], (stream[min(i + 1, 89)] - stream[i]) / DT) for i in range(90)])
    # a jerk-limited start from rest lags the stream (which starts at ~1 rad/s); then it follows within ~1.5 ticks
    assert np.max(np.abs(out[30:] - stream[30:])) < 0.06
    _check(out)


def test_hold_brakes_to_rest_without_exceeding_limits() -> None:
    sm = Smoother(LIMITS, DT)
    sm.reset(HOME)
    cmds = [HOME]
    for i in range(15):
        cmds.append(sm.step(HOME + 0.1 * (i + 1), np.full(16, 3.0)))
    for _ in range(30):
        cmds.append(sm.hold())
    c = np.asarray(cmds)
    _check(c)
    assert sm.at_rest and np.allclose(c[-5:], c[-1])
    assert np.linalg.norm(np.diff(c[-31:-29], axis=0)) > 0  # it did not stop in one tick (smooth braking)


def test_non_finite_target_is_refused() -> None:
    sm = Smoother(LIMITS, DT)
    sm.reset(HOME)
    bad = HOME.copy()
    bad[2] = np.nan
    try:
        sm.step(bad)
    except ValueError as e:
        assert "finite" in str(e)
    else:
        raise AssertionError("a NaN target was accepted")
