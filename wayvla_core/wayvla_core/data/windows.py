"""Planner windows and expert segments from an episode and its waypoints (paper §3, §4.1), and σ_Δ for NGM.

Time indexing. Step t of an episode has the measured state ``state[t]`` and images observed when command
``actions[t]`` is issued. Extraction runs on the trajectory of commanded configurations with the initial
measured configuration prepended, ``traj = [state[0, :n], actions[0, :n], ..., actions[N-1, :n]]`` (N + 1
frames), so frame f >= 1 is the configuration commanded at step f - 1, and a segment (s, e] of the DP is the
commands ``actions[s : e]``. Hence for boundary frames ``b_0 = 0 < b_1 < ... < b_K = N`` (the waypoint frames):

* waypoint i: ``q_i = actions[b_{i+1} - 1, :n]`` (the segment's last command), ``g_i`` the commanded gripper
  over the segment (constant: gripper changes are forced boundaries), ``d_i = b_{i+1} - b_i``;
* expert segment i starts at step ``s_i = b_i``: start state ``state[s_i]``, observation at step ``s_i``, and the
  D actions ``actions[s_i : s_i + D]`` (the first d_i are executed; entries past the episode end repeat the last
  action and are marked invalid in ``action_mask``);
* planner window at boundary b_i (i < K): observation, state and images at step ``b_i + shift``, targets the next
  <= M waypoints, with the d = 0 end block when the episode ends inside the window (at most M blocks counting
  the end block). A shift of -1 / +1 moves the observation one step while the targets stay fixed, so the first
  duration becomes d_0 + 1 (which may be the code 33) / d_0 - 1 (a shift that would make it 0 is not offered).

The current gripper state for the planner's state block is the commanded one (``gripper_closed[t - 1]``; at
t = 0 the measured width), because a gripper closed on an object can stay wider than the closed threshold.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from wayvla_core.data.episode import Episode
from wayvla_core.profiles import RobotProfile
from wayvla_core.tokenizer import NormStats
from wayvla_core.types import Waypoint
from wayvla_core.waypoints import extract_waypoints


@dataclass
class PlannerWindow:
    step: int  # observation step (boundary + shift)
    boundary: int  # the waypoint frame b_i the window belongs to
    shift: int
    state: np.ndarray  # (action_dim,) measured at `step`
    gripper_closed: np.ndarray  # (n_gripper,) current gripper state for the state block
    targets: list[Waypoint]  # <= M executable target blocks (first duration adjusted by the shift)
    ends: bool  # a d = 0 end block follows the targets


@dataclass
class ExpertSegment:
    step: int  # s_i
    index: int  # i, the waypoint's position in the episode
    start_state: np.ndarray  # (action_dim,) state[s_i]
    gripper_closed_now: np.ndarray  # (n_gripper,) current gripper state at s_i
    waypoint: Waypoint  # (q_i, g_i, d_i)
    actions: np.ndarray  # (D, action_dim) actions[s_i : s_i + D], padded with the last action
    action_mask: np.ndarray  # (D,) bool, False past the episode end


def episode_trajectory(ep: Episode, profile: RobotProfile) -> tuple[np.ndarray, np.ndarray]:
    """(traj (N+1, n_config), gripper (N+1, n_gripper) bool) on which waypoints are extracted."""
    n = profile.n_config
    traj = np.concatenate([ep.state[:1, :n], ep.actions[:, :n]], axis=0)
    grip = np.concatenate([ep.gripper_closed[:1], ep.gripper_closed], axis=0)
    return traj, grip


def episode_waypoint_frames(ep: Episode, profile: RobotProfile, eta: float | None = None,
                            max_duration: int | None = None) -> np.ndarray:
    """Waypoint frames b_1..b_K (b_K = N) of an episode, in the frame indexing of the module docstring."""
    traj, grip = episode_trajectory(ep, profile)
    return extract_waypoints(traj, grip, profile.eta if eta is None else eta,
                             profile.max_duration if max_duration is None else max_duration)


def episode_waypoints(ep: Episode, profile: RobotProfile, frames: np.ndarray) -> list[Waypoint]:
    n = profile.n_config
    bounds = np.concatenate([[0], frames])
    return [
        Waypoint(q=ep.actions[e - 1, :n].copy(), gripper_closed=ep.gripper_closed[e - 1].copy(), duration=int(e - s))
        for s, e in zip(bounds[:-1], bounds[1:], strict=True)
    ]


def current_gripper(ep: Episode, profile: RobotProfile, step: int) -> np.ndarray:
    if step == 0:
        return profile.gripper_closed(ep.state[0, profile.n_config :])
    return ep.gripper_closed[step - 1].copy()


def _check_frames(ep: Episode, frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size == 0 or frames[-1] != ep.n_steps or frames[0] < 1 or np.any(np.diff(frames) < 1):
        raise ValueError(f"waypoint frames must increase from >= 1 to N = {ep.n_steps}; use episode_waypoint_frames")
    return frames


def planner_window(ep: Episode, profile: RobotProfile, frames: np.ndarray, i: int, shift: int = 0) -> PlannerWindow:
    """The window at boundary b_i (b_0 = 0), observed at step b_i + shift."""
    frames = _check_frames(ep, frames)
    bounds = np.concatenate([[0], frames])
    if not 0 <= i < len(frames):
        raise ValueError(f"window index must be in 0..{len(frames) - 1}, got {i}")
    if shift not in valid_shifts(frames, i, ep.n_steps):
        raise ValueError(f"shift {shift} is not valid at boundary {i} (valid: {valid_shifts(frames, i, ep.n_steps)})")
    step = int(bounds[i]) + shift
    targets, ends = window_targets(episode_waypoints(ep, profile, frames)[i:], profile.max_blocks)
    targets[0].duration = targets[0].duration - shift
    return PlannerWindow(step=step, boundary=int(bounds[i]), shift=shift, state=ep.state[step].copy(),
                         gripper_closed=current_gripper(ep, profile, step), targets=targets, ends=ends)


def window_targets(remaining: Sequence[Waypoint], max_blocks: int, n_remaining: int | None = None
                   ) -> tuple[list[Waypoint], bool]:
    """(copies of the target waypoints, ends) of a window whose waypoints from its boundary on are ``remaining``
    (``n_remaining`` of them in all when only the first are given): up to ``max_blocks``, or one fewer and the end
    block where the rest fits."""
    n = len(remaining) if n_remaining is None else n_remaining
    ends = n <= max_blocks - 1  # room for the end block inside the M blocks
    return [Waypoint(w.q, w.gripper_closed, w.duration) for w in remaining[: max_blocks - 1 if ends else max_blocks]
            ][:n], ends


def valid_shifts(frames: np.ndarray, i: int, n_steps: int) -> list[int]:
    """Shifts in {-1, 0, +1} that keep the observation inside the episode and the first duration in 1..33."""
    bounds = np.concatenate([[0], np.asarray(frames, dtype=np.int64)])
    b, d0 = int(bounds[i]), int(bounds[i + 1] - bounds[i])
    return [s for s in (-1, 0, 1) if 0 <= b + s < n_steps and 1 <= d0 - s <= 33]


def planner_windows(ep: Episode, profile: RobotProfile, frames: np.ndarray) -> list[PlannerWindow]:
    """One unshifted window per boundary b_0..b_{K-1}."""
    frames = _check_frames(ep, frames)
    return [planner_window(ep, profile, frames, i) for i in range(len(frames))]


def expert_segment(ep: Episode, profile: RobotProfile, frames: np.ndarray, i: int) -> ExpertSegment:
    frames = _check_frames(ep, frames)
    bounds = np.concatenate([[0], frames])
    D, N = profile.max_duration, ep.n_steps
    s = int(bounds[i])
    wp = episode_waypoints(ep, profile, frames)[i]
    idx = np.arange(s, s + D)
    mask = idx < N
    acts = ep.actions[np.minimum(idx, N - 1)].copy()
    return ExpertSegment(step=s, index=i, start_state=ep.state[s].copy(),
                         gripper_closed_now=current_gripper(ep, profile, s), waypoint=wp, actions=acts,
                         action_mask=mask)


def expert_segments(ep: Episode, profile: RobotProfile, frames: np.ndarray) -> list[ExpertSegment]:
    frames = _check_frames(ep, frames)
    return [expert_segment(ep, profile, frames, i) for i in range(len(frames))]


def sigma_delta(segments: Sequence[ExpertSegment], stats: NormStats, n_config: int | None = None) -> np.ndarray:
    """σ_Δ,j = max(1.4826·MAD_j, 0.25·std_j, 1e-3) over normalized displacements normalize(q_i) - normalize(s_i).

    Returned in normalized units (n_config,): NGM computes Δ̂ = (normalize(q_i) - normalize(s_i)) / σ_Δ.
    ``stats`` may cover the configuration or the whole action vector (its first n_config entries are used).
    """
    if not segments:
        raise ValueError("sigma_delta needs at least one expert segment")
    n = n_config if n_config is not None else segments[0].waypoint.q.shape[0]
    st = NormStats(stats.q01[:n], stats.q99[:n])
    q = np.stack([seg.waypoint.q for seg in segments])
    s = np.stack([seg.start_state[:n] for seg in segments])
    delta = st.normalize(q) - st.normalize(s)  # (S, n)
    mad = np.median(np.abs(delta - np.median(delta, axis=0)), axis=0)
    return np.maximum.reduce([1.4826 * mad, 0.25 * delta.std(axis=0), np.full(n, 1e-3)])
