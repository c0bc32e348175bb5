"""The bridge's pacing core without ROS: real-time factor held, publish rates on the sim clock, slow
rendering never stalls physics, subset commands merged and clamped, resets re-anchor the clock."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from wayvla_core.robots import dual_ar5_5 as robot
from wayvla_sim.realtime import MirrorRenderer, Pacer, Schedule, SimRunner
from wayvla_sim.sim import DualArmSim

CAMS = ("external", "left_wrist", "right_wrist")


def test_schedule_fires_once_per_period_and_skips_missed_events() -> None:
    s = Schedule(0.01)
    fired = [t for t in np.arange(0, 1.0, 1 / 600) if s.due(t)]
    assert len(fired) == 100 and np.allclose(np.diff(fired), 0.01, atol=1 / 600)
    s = Schedule(0.1)
    assert s.due(0.0) and s.due(0.55) and not s.due(0.58)  # a long gap gives one event, not a burst of five
    assert s.due(0.6)


def test_pacer_targets_and_drops_backlog() -> None:
    p = Pacer(2.0, max_lag_s=0.25)
    p.anchor(wall=10.0, sim=1.0)
    assert p.target(10.5) == pytest.approx(2.0)
    assert p.steps_due(10.05, 1.0, 0.01) == 10  # 0.1 s behind at dt 0.01
    assert p.steps_due(11.0, 1.0, 0.01) == -1  # 2 s behind: re-anchored instead of sprinting
    assert p.target(11.0) == pytest.approx(1.0) and p.wall_at(1.5) == pytest.approx(11.25)
    with pytest.raises(ValueError):
        Pacer(0.0)


class SlowRenderer(MirrorRenderer):
    """A renderer taking `delay` s per frame that records how far the physics got while it rendered."""

    def __init__(self, delay: float) -> None:
        super().__init__(lambda: DualArmSim(image_size=32))
        self.delay = delay
        self.physics: object = None
        self.progress: list[tuple[float, float]] = []  # (wall s, sim s) spent in each render

    def render(self, scene, state, camera):  # noqa: ANN001, ANN201
        w0, s0 = time.monotonic(), self.physics.time
        time.sleep(self.delay)
        self.progress.append((time.monotonic() - w0, self.physics.time - s0))
        return super().render(scene, state, camera)


def _run(runner: SimRunner, wall_s: float) -> tuple[float, float]:
    runner.start()
    t0, s0 = time.monotonic(), runner.clock()
    time.sleep(wall_s)
    t1, s1 = time.monotonic(), runner.clock()
    runner.stop()
    return t1 - t0, s1 - s0


# The machine these run on is shared and often overloaded, so timing checks are one-sided where
# load can only make things slower, and "keeps the factor" is asserted unless the runner itself
# reported that it fell behind (lag_resets), which is the behaviour a user relies on.


def test_runner_holds_real_time_factor_and_rates() -> None:
    states, frames = [], {c: 0 for c in CAMS}
    lock = threading.Lock()

    def on_image(cam: str, clock: float, rgb: np.ndarray) -> None:
        assert rgb.shape == (32, 32, 3) and rgb.dtype == np.uint8
        with lock:
            frames[cam] += 1

    runner = SimRunner(DualArmSim(image_size=32), real_time_factor=0.5, joint_state_hz=100.0,
                       camera_hz=dict.fromkeys(CAMS, 10.0), on_joint_state=lambda t, q, dq: states.append(t),
                       on_image=on_image, renderer=MirrorRenderer(lambda: DualArmSim(image_size=32)))
    runner.reset("pepper_swap", 7)
    wall, sim = _run(runner, 2.0)
    c = runner.counters
    assert sim / wall < 0.55, f"ran faster than the factor: {sim:.2f} sim s in {wall:.2f} wall s"
    assert c.lag_resets > 0 or sim / wall > 0.4, f"fell behind without saying so: {sim:.2f} sim s in {wall:.2f} s"
    assert len(states) / sim == pytest.approx(100.0, rel=0.05)  # rates are per simulated second
    assert np.all(np.diff(states) > 0)
    for cam in CAMS:  # at most one frame per period; fewer only when frames were superseded (counted)
        assert 1 <= frames[cam] <= 10 * sim + 2, (cam, frames, c)
        assert c.frames_dropped > 0 or frames[cam] >= 0.7 * 10 * sim, (cam, frames, c)


def test_slow_rendering_does_not_stall_physics() -> None:
    renderer = SlowRenderer(delay=0.2)
    runner = SimRunner(DualArmSim(image_size=32), real_time_factor=1.0, camera_hz=dict.fromkeys(CAMS, 10.0),
                       on_image=lambda *a: None, renderer=renderer)
    renderer.physics = runner.sim
    runner.reset("shelf_placement", 3)
    _run(runner, 1.5)
    during_physics = renderer.progress[len(CAMS):]  # the warm-up renders each camera once before physics starts
    wall = sum(w for w, _ in during_physics)
    sim = sum(s for _, s in during_physics)
    # Rendering under the physics lock would give 0 simulated seconds during renders.
    assert len(during_physics) >= 3 and sim > 0.3 * wall, f"{sim:.2f} sim s during {wall:.2f} s of rendering"
    assert runner.counters.frames_dropped > 0  # 0.6 s of rendering per 0.1 s period: frames are superseded


def test_commands_merge_by_index_clamp_and_reset_reanchors() -> None:
    runner = SimRunner(DualArmSim(image_size=32), real_time_factor=1.0)
    runner.reset("pepper_banana", 11)
    q0 = runner.target.copy()
    lo, hi = robot.all_position_limits()
    n = runner.command(np.array([0, 15]), np.array([q0[0] + 0.2, 1.0]))
    assert n == 1 and runner.counters.targets_clamped == 1
    assert runner.target[0] == pytest.approx(q0[0] + 0.2) and runner.target[15] == hi[15]
    assert np.array_equal(runner.target[1:15], q0[1:15])
    assert np.allclose(runner.sim.command(), runner.target)
    runner.start()
    time.sleep(0.6)
    assert runner.sim.joint_positions()[0] == pytest.approx(q0[0] + 0.2, abs=0.03)
    clock = runner.clock()
    runner.reset("pepper_swap", 12)
    assert runner.status()["task"] == "pepper_swap" and runner.status()["sim_time"] < 0.1
    assert runner.clock() >= clock  # the published clock never runs backwards across a reset
    with pytest.raises(ValueError):
        runner.reset("nope", 0)
    assert runner.status()["task"] == "pepper_swap"
    runner.stop()
    assert np.all(runner.sim.joint_positions() >= lo - 1e-3)


def test_the_first_success_step_is_latched_until_the_next_reset() -> None:
    """The demo polls the bridge every 0.5 s: the step at which the task was first solved decides whether it was
    solved within the budget, even if the check no longer holds (or the budget is spent) when it is polled."""
    runner = SimRunner(DualArmSim(image_size=32), real_time_factor=2.0)
    runner.reset("pepper_banana", 5)
    t0 = runner.sim.time
    runner.sim.success = lambda: 0.3 <= runner.sim.time - t0 < 0.5  # solved from 0.3 s to 0.5 s of sim time
    assert runner.status()["first_success_step"] is None
    runner.start()
    time.sleep(0.6)  # >= 1.2 simulated s at factor 2
    s = runner.status()
    runner.stop()
    assert s["sim_time"] > 0.6 and not s["success"]  # no longer holds ...
    assert s["first_success_step"] in (9, 10), s  # ... but was first met at control step 9-10 (0.3 s at 30 Hz)
    runner.reset("pepper_banana", 5)
    assert runner.status()["first_success_step"] is None
