"""The ruckig smoother: every command within the position / velocity / acceleration limits; holds brake smoothly."""

from __future__ import annotations

import numpy as np

from tests.support.fakes import HOME, LIMITS
from wayvla_core.control.controller import ControllerConfig
from wayvla_core.control.smoothing import Smoother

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


def _jerk_limited_stream(keys: list[np.ndarray], speed: float = 0.5) -> np.ndarray:
    """30 Hz positions through keyframes from rest, as the scripted experts make them (ruckig at `speed` x limits)."""
    import ruckig

    n = 16
    otg, inp, out = ruckig.Ruckig(n, DT), ruckig.InputParameter(n), ruckig.OutputParameter(n)
    inp.max_velocity = (speed * LIMITS.velocity).tolist()
    inp.max_acceleration = (speed * LIMITS.acceleration).tolist()
    inp.max_jerk = (speed * LIMITS.jerk).tolist()
    inp.current_position, inp.current_velocity, inp.current_acceleration = HOME.tolist(), [0.0] * n, [0.0] * n
    stream = []
    for k in keys:
        inp.target_position = k.tolist()
        while True:
            res = otg.update(inp, out)
            stream.append(np.array(out.new_position))
            out.pass_to_input(inp)
            if res == ruckig.Result.Finished:
                break
    return np.asarray(stream)


def _track(stream: np.ndarray, lead: int = ControllerConfig().smoother_lead_ticks) -> np.ndarray:
    """As the executor streams a segment: each tick the smoother goes for the action `lead` ticks ahead, at rest."""
    sm = Smoother(LIMITS, DT)
    sm.reset(stream[0])
    return np.asarray([sm.step(stream[min(i + lead, len(stream) - 1)]) for i in range(len(stream))])


def test_follows_a_jerk_limited_stream_from_rest_without_moving_the_wrong_way() -> None:
    # An action stream within half the limits must come out nearly as it went in. (The old way, each action as
    # the target with the stream's velocity, lagged such a stream by up to 0.18 rad and first moved every joint
    # the wrong way: a target too close for its velocity makes ruckig back up.)
    arm = np.arange(16) < 14
    keys = [HOME + 0.8 * arm, HOME - 0.4 * arm, HOME]
    stream = _jerk_limited_stream(keys)
    out = _track(stream)
    _check(out)
    err = np.abs(out - stream)[:, arm]
    assert err.max() < 0.1 and np.sqrt(np.mean(err**2)) < 0.03  # the old way: 0.18 and 0.075
    step, want = np.diff(out[:, arm], axis=0), np.diff(stream[:, arm], axis=0)
    moving = np.abs(want) > 1e-3
    against = np.sign(step[moving]) == -np.sign(want[moving])
    assert against.mean() < 0.04  # only a tick or two of lag where the stream turns round (the old way: 19 %)
    # and it never overshoots the stream (a velocity servo overshot this one by 0.04 rad, a faster one by 0.17)
    assert np.all(out[:, arm].max(0) <= stream[:, arm].max(0) + 1e-3)
    assert np.all(out[:, arm].min(0) >= stream[:, arm].min(0) - 1e-3)


def test_noise_on_the_action_stream_is_filtered_not_amplified() -> None:
    # The expert's actions carry a few mrad of tick-to-tick noise; the command follows the underlying motion.
    arm = np.arange(16) < 14
    clean = _jerk_limited_stream([HOME + 0.6 * arm, HOME])
    noisy = clean + np.random.default_rng(0).normal(0, 0.005, clean.shape) * arm
    out = _track(noisy)
    _check(out)
    err = np.abs(out - clean)[:, arm]
    assert np.sqrt(np.mean(err**2)) < 0.025 and err.max() < 0.08  # the old way: 0.14 and 0.44
    # smoother than its input: the commands' second differences are a fraction of the noisy stream's
    assert np.abs(np.diff(out[:, arm], 2, axis=0)).mean() < 0.4 * np.abs(np.diff(noisy[:, arm], 2, axis=0)).mean()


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
