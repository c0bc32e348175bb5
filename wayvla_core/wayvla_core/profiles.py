"""Robot profiles: joint/slot layout, control rate, extraction threshold, limits.

A profile fixes the waypoint token group `<wp> q_1..q_n g_1..g_k <dur> d` (paper §4.1), so the block
length and the serial-pass counts of Token-AR / Block-AR follow from it:

    dual_arm: 14 joints + 2 grippers -> 19 tokens/block, 120 Token-AR passes, 8 Block-AR passes (M = 7)
    libero:   6-D end effector + 1 gripper -> 10 tokens/block, 57 Token-AR passes, 8 Block-AR passes
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

ARM_JOINTS = 7


@dataclass(frozen=True)
class Limits:
    """Kinematic limits over the action vector (config dims, then gripper widths). SI units (rad or m)."""

    position_lo: np.ndarray  # (action_dim,)
    position_hi: np.ndarray  # (action_dim,)
    velocity: np.ndarray  # (action_dim,) per second
    acceleration: np.ndarray  # (action_dim,) per second^2
    jerk: np.ndarray  # (action_dim,) per second^3


@dataclass(frozen=True)
class RobotProfile:
    name: str
    config_names: tuple[str, ...]
    gripper_names: tuple[str, ...]
    control_hz: float
    eta: float  # AWE reconstruction-error threshold, config units (rad for dual_arm)
    max_duration: int = 32  # D: expert horizon, the longest segment, steps
    max_blocks: int = 7  # M: most waypoint blocks decoded per plan
    camera_names: tuple[str, ...] = ()
    gripper_closed_below: float = 0.0425  # commanded width (m) under which a gripper counts as closed
    gripper_open_width: float = 0.085  # width (m) commanded for an open gripper
    robot_module: str | None = None  # robot description module that holds the limits

    @property
    def n_config(self) -> int:
        return len(self.config_names)

    @property
    def n_gripper(self) -> int:
        return len(self.gripper_names)

    @property
    def action_dim(self) -> int:
        return self.n_config + self.n_gripper

    @property
    def joint_names(self) -> tuple[str, ...]:
        """All names of the action/state vector, config first then grippers."""
        return self.config_names + self.gripper_names

    @property
    def block_len(self) -> int:
        return 1 + self.n_config + self.n_gripper + 1 + 1  # <wp> q.. g.. <dur> d

    @property
    def value_slots_per_block(self) -> int:
        return self.n_config + self.n_gripper + 1  # slots a decoder must fill (structural tokens are fixed)

    @property
    def token_ar_max_passes(self) -> int:
        return 1 + self.max_blocks * self.value_slots_per_block  # prefill + one pass per value token

    @property
    def block_ar_max_passes(self) -> int:
        return 1 + self.max_blocks  # prefill + one pass per block

    def gripper_closed(self, widths: np.ndarray) -> np.ndarray:
        """Commanded gripper widths (..., n_gripper) -> closed flags (CONVENTIONS.md: width < 0.0425 m)."""
        return np.asarray(widths) < self.gripper_closed_below

    def gripper_widths(self, closed: np.ndarray) -> np.ndarray:
        """Closed flags -> commanded widths (0 = closed, open width otherwise)."""
        return np.where(np.asarray(closed, dtype=bool), 0.0, self.gripper_open_width)

    def limits(self) -> Limits:
        """Position/velocity/acceleration/jerk limits from the robot description (imported lazily)."""
        if self.robot_module is None:
            raise ValueError(f"profile {self.name!r} has no robot description, so it has no kinematic limits")
        try:
            robot = importlib.import_module(self.robot_module)
        except ModuleNotFoundError as e:
            raise RuntimeError(
                f"profile {self.name!r} takes its limits from {self.robot_module}, which cannot be imported ({e}); "
                "install/build wayvla_core with the robot description"
            ) from e
        if tuple(robot.JOINT_NAMES) != self.config_names or tuple(robot.GRIPPER_NAMES) != self.gripper_names:
            raise RuntimeError(f"{self.robot_module} joint names disagree with profile {self.name!r}")
        lo, hi = (np.asarray(v, dtype=np.float64) for v in robot.position_limits())
        stroke = float(robot.GRIPPER_STROKE_M)
        k = self.n_gripper
        # Gripper rates: the description's 2F-85 speed (150 mm/s); acceleration/jerk are smoothing bounds of ours.
        g_vel = float(getattr(getattr(robot, "GRIPPER", None), "speed", 0.15))
        g_acc = float(getattr(robot, "GRIPPER_ACCELERATION_MPS2", 1.5))
        g_jerk = float(getattr(robot, "GRIPPER_JERK_MPS3", 30.0))
        return Limits(
            position_lo=np.concatenate([lo, np.zeros(k)]),
            position_hi=np.concatenate([hi, np.full(k, stroke)]),
            velocity=np.concatenate([np.asarray(robot.velocity_limits(), float), np.full(k, g_vel)]),
            acceleration=np.concatenate([np.asarray(robot.acceleration_limits(), float), np.full(k, g_acc)]),
            jerk=np.concatenate([np.asarray(robot.jerk_limits(), float), np.full(k, g_jerk)]),
        )


_PROFILES: dict[str, RobotProfile] = {
    "dual_arm": RobotProfile(
        name="dual_arm",
        config_names=tuple(f"{arm}_joint_{i}" for arm in ("left", "right") for i in range(1, ARM_JOINTS + 1)),
        gripper_names=("left_gripper", "right_gripper"),
        control_hz=30.0,
        eta=0.015,
        camera_names=("external", "left_wrist", "right_wrist"),
        robot_module="wayvla_core.robots.dual_ar5_5",
    ),
    "libero": RobotProfile(
        name="libero",
        config_names=("x", "y", "z", "rx", "ry", "rz"),
        gripper_names=("gripper",),
        control_hz=20.0,
        eta=0.008,
        camera_names=("agentview", "wrist"),
    ),
}


def profile_names() -> list[str]:
    return sorted(_PROFILES)


def get_profile(name: str) -> RobotProfile:
    try:
        return _PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown robot profile {name!r}; known profiles: {', '.join(profile_names())}") from None
