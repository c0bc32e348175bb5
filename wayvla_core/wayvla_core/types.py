"""Plain data types shared by every part of wayvla (no ROS, no torch)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

VALUE_BINS = ("mode", "median")  # how a greedy plan decode picks a value slot's bin: most probable or median
# the expert's Euler steps: eager, one step or all steps through torch.compile, one step exported to ONNX Runtime
COMPILE_MODES = ("eager", "step", "loop", "onnx")
PLANNER_COMPILE_MODES = ("eager", "onnx")  # the planner's decode passes: eager, or through ONNX Runtime


@dataclass
class Waypoint:
    """w_i = (q_i, g_i, d_i) of the paper's eq. 1."""

    q: np.ndarray  # (n_config,) target configuration, rad (dual_arm) or profile units (libero)
    gripper_closed: np.ndarray  # (n_gripper,) bool, True = closed
    duration: int  # control steps to reach q, 1..D


@dataclass
class Plan:
    """A decoded plan: K <= M executable waypoints, and whether a d = 0 block ended it."""

    waypoints: list[Waypoint]
    ends: bool
    decoder: str = "block_ar"  # "block_ar" | "token_ar"
    backbone_passes: int = 0  # serial backbone passes, prefill included
    pass_times_s: list[float] = field(default_factory=list)  # wall time of each pass, s


@dataclass
class Observation:
    """What the policy sees at one instant. Images arrive as the cameras give them (H, W, 3 uint8 RGB)."""

    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8
    state: np.ndarray  # (n_config + n_gripper,) measured joints then gripper commands/values
    instruction: str
    stamp_s: float = 0.0  # observation time, s
    # (n_gripper,) bool, the *commanded* gripper state (True = closed), as training reads it (data.windows).
    # None: thresholded from the measured widths in ``state``, which reads a gripper closed on an object (held
    # open by it) as open, so only right while nothing is held (e.g. at the start of an episode).
    gripper_closed: np.ndarray | None = None


def blank_observation(cfg: Any, profile: Any) -> Observation:
    """Black images of a model config's cameras (``cfg.cameras``, ``cfg.image_size``), the profile's zero
    configuration with open grippers, "warm up": the input of a node's warm-up call."""
    s = np.zeros(profile.action_dim)
    s[profile.n_config:] = profile.gripper_widths(np.zeros(profile.n_gripper, dtype=bool))
    img = np.zeros((cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    return Observation({c: img for c in cfg.cameras}, s, "warm up")
