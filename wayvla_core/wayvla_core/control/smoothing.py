"""Jerk-limited command smoothing with ruckig's online trajectory generation (no ROS).

Every control tick the smoother is told where the expert wants the robot (the executor passes the
action `smoother_lead_ticks` ahead, to be reached at rest; an optional target velocity is honoured) and
ruckig's `update()` advances one period toward it within the profile's velocity / acceleration / jerk
limits. Only the community `update()`
is used: ruckig's intermediate-waypoint feature calls a cloud service and is never touched.

Holding is the same call with the target set to "stop": zero target velocity through the velocity
control interface, so the arms brake smoothly instead of jumping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import ruckig

from wayvla_core.profiles import Limits


@dataclass
class SmootherState:
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


class Smoother:
    """One ruckig instance over the full action vector (joints then grippers)."""

    def __init__(self, limits: Limits, dt: float, position_margin: float = 1e-3) -> None:
        self.limits = limits
        self.dt = float(dt)
        self.dofs = len(limits.velocity)
        # Targets stay `position_margin` inside the position limits so the braking overshoot of a
        # jerk-limited profile cannot cross them.
        span = limits.position_hi - limits.position_lo
        margin = np.minimum(position_margin, 0.25 * span)
        self.lo = limits.position_lo + margin
        self.hi = limits.position_hi - margin
        self._otg = ruckig.Ruckig(self.dofs, self.dt)
        self._inp = ruckig.InputParameter(self.dofs)
        self._out = ruckig.OutputParameter(self.dofs)
        self._inp.max_velocity = limits.velocity.tolist()
        self._inp.max_acceleration = limits.acceleration.tolist()
        self._inp.max_jerk = limits.jerk.tolist()
        self._inp.min_position = limits.position_lo.tolist()
        # Each joint tracks its own stream time-optimally: a streaming target has no common arrival time.
        self._inp.synchronization = ruckig.Synchronization.No
        self._inp.max_position = limits.position_hi.tolist()
        self.state: SmootherState | None = None
        self.errors = 0  # ruckig calls that failed (the previous command is repeated instead)

    @property
    def ready(self) -> bool:
        return self.state is not None

    def reset(self, position: np.ndarray) -> None:
        """Start from `position` at rest (the measured state, at start-up or after a resync)."""
        p = np.clip(np.asarray(position, dtype=np.float64), self.limits.position_lo, self.limits.position_hi)
        self.state = SmootherState(p, np.zeros(self.dofs), np.zeros(self.dofs))
        self._otg.reset()

    @property
    def at_rest(self) -> bool:
        s = self.state
        return s is not None and bool(np.all(np.abs(s.velocity) < 1e-6) and np.all(np.abs(s.acceleration) < 1e-5))

    def step(self, target: np.ndarray, target_velocity: np.ndarray | None = None) -> np.ndarray:
        """Advance one tick toward `target` (clipped into the limits); returns the new command."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (self.dofs,) or not np.all(np.isfinite(target)):
            raise ValueError(f"smoother target must be {self.dofs} finite values, got {target!r}")
        tv = np.zeros(self.dofs) if target_velocity is None else np.asarray(target_velocity, dtype=np.float64)
        tv = np.where(np.isfinite(tv), tv, 0.0)
        target = np.clip(target, self.lo, self.hi)
        tv = np.clip(tv, -self.limits.velocity, self.limits.velocity)
        # The feed-forward velocity must be brakeable in the room left to the position limit, or ruckig
        # would overshoot it.
        room = np.where(tv > 0, self.hi - target, target - self.lo)
        cap = 0.7 * np.sqrt(2.0 * self.limits.acceleration * np.maximum(room, 0.0))
        tv = np.clip(tv, -cap, cap)
        # Near a position limit the allowed speed toward it shrinks to what can still be braked in the
        # room left (ruckig's community version does not keep the trajectory inside position limits).
        p = self.state.position if self.state is not None else target
        vmax = self.limits.velocity
        up = np.minimum(vmax, np.sqrt(self.limits.acceleration * np.maximum(self.hi - p, 0.0)) + 0.05 * vmax)
        down = np.minimum(vmax, np.sqrt(self.limits.acceleration * np.maximum(p - self.lo, 0.0)) + 0.05 * vmax)
        self._inp.max_velocity, self._inp.min_velocity = up.tolist(), (-down).tolist()
        tv = np.clip(tv, -down, up)
        self._inp.control_interface = ruckig.ControlInterface.Position
        self._inp.target_position = target.tolist()
        self._inp.target_velocity = tv.tolist()
        self._inp.target_acceleration = [0.0] * self.dofs
        return self._update()

    def hold(self) -> np.ndarray:
        """Advance one tick of a smooth stop (zero target velocity); at rest the position stays put."""
        if self.at_rest:
            return self.state.position.copy()
        self._inp.max_velocity = self.limits.velocity.tolist()
        self._inp.min_velocity = (-self.limits.velocity).tolist()
        self._inp.control_interface = ruckig.ControlInterface.Velocity
        self._inp.target_velocity = [0.0] * self.dofs
        self._inp.target_acceleration = [0.0] * self.dofs
        return self._update()

    def _update(self) -> np.ndarray:
        if self.state is None:
            raise RuntimeError("smoother used before reset(position)")
        s = self.state
        self._inp.current_position = s.position.tolist()
        self._inp.current_velocity = np.clip(s.velocity, -self.limits.velocity, self.limits.velocity).tolist()
        self._inp.current_acceleration = np.clip(s.acceleration, -self.limits.acceleration,
                                                 self.limits.acceleration).tolist()
        try:
            result = self._otg.update(self._inp, self._out)
        except (ruckig.RuckigError, RuntimeError, ValueError):  # or a result code the binding does not know
            result = ruckig.Result.Error
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            # Never send what ruckig could not compute: repeat the last command, brake the state.
            self.errors += 1
            self.state = SmootherState(s.position.copy(), np.zeros(self.dofs), np.zeros(self.dofs))
            return s.position.copy()
        p = np.clip(np.asarray(self._out.new_position), self.limits.position_lo, self.limits.position_hi)
        self.state = SmootherState(p, np.asarray(self._out.new_velocity), np.asarray(self._out.new_acceleration))
        return p.copy()
