"""AWE waypoint extraction with gripper and horizon constraints (paper §4.1), and segment statistics.

Frames ``0..N-1`` of a trajectory ``config (N, n)``. A waypoint set ``W`` (frame indices, ``0 ∉ W``,
``N-1 ∈ W``) splits it into segments ``(s, e]`` between consecutive boundaries ``{0} ∪ W``. The dynamic program
returns a set of minimal size such that

* every segment's reconstruction error is at most ``eta``: the error of segment ``(s, e)`` is the maximum over
  its frames ``s < t < e`` of the Euclidean (L2) norm, over the n configuration dimensions, of
  ``config[t] - lerp(config[s], config[e], (t - s) / (e - s))`` (time-linear interpolation, as a waypoint
  executor that moves at constant speed per segment reproduces it);
* every gap ``e - s`` lies in ``[1, D]`` (``D = max_duration``, the expert horizon), enforced inside the DP;
* every gripper transition of any gripper is a boundary: if ``gripper_closed[t] != gripper_closed[t - 1]``,
  frame ``t - 1`` (the last frame before the change) is a keyframe, so the gripper is constant over the frames
  ``s < t <= e`` of every segment and equals the waypoint's ``g``.

Gaps of 1 have zero error, so a solution always exists. Cost: O(N·D²·n) vectorized per gap length, plus an
O(N·D) DP; a 634 x 14 episode takes a few milliseconds (``bench/waypoint_extraction.py``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from wayvla_core.types import Waypoint


def _check(config: np.ndarray, gripper_closed: np.ndarray | None, eta: float, max_duration: int):
    config = np.asarray(config, dtype=np.float64)
    if config.ndim != 2 or config.shape[0] < 2:
        raise ValueError(f"config must be (N, n) with N >= 2 frames, got shape {config.shape}")
    if not np.all(np.isfinite(config)):
        raise ValueError("config contains non-finite values")
    N = config.shape[0]
    if gripper_closed is None:
        gripper_closed = np.zeros((N, 0), dtype=bool)
    gripper_closed = np.asarray(gripper_closed, dtype=bool)
    if gripper_closed.ndim == 1:
        gripper_closed = gripper_closed[:, None]
    if gripper_closed.shape[0] != N:
        raise ValueError(f"gripper_closed has {gripper_closed.shape[0]} frames, config has {N}")
    if not eta >= 0:
        raise ValueError(f"eta must be >= 0, got {eta}")
    if int(max_duration) < 1:
        raise ValueError(f"max_duration must be >= 1, got {max_duration}")
    return config, gripper_closed, int(max_duration)


def segment_errors(config: np.ndarray, max_duration: int) -> np.ndarray:
    """err[L - 1, s] = reconstruction error of segment (s, s + L) for L = 1..D (inf where s + L >= N)."""
    N = config.shape[0]
    D = min(max_duration, N - 1)
    err = np.full((max_duration, N), np.inf)
    err[0, : N - 1] = 0.0
    for L in range(2, D + 1):
        S = N - L  # segments (s, s + L) for s in 0..S-1
        m = np.arange(1, L) / L  # (L-1,) interpolation fractions of the interior frames
        a, b = config[:S], config[L:]  # (S, n) start and end points
        idx = np.arange(S)[:, None] + np.arange(1, L)[None, :]  # (S, L-1) interior frame indices
        diff = config[idx] - (a[:, None, :] + m[None, :, None] * (b - a)[:, None, :])  # (S, L-1, n)
        err[L - 1, :S] = np.sqrt(np.einsum("slk,slk->sl", diff, diff).max(axis=1))
    return err


def forced_keyframes(gripper_closed: np.ndarray) -> np.ndarray:
    """Frames t - 1 for every t with a gripper change between t - 1 and t (excluding frame 0)."""
    g = np.asarray(gripper_closed, dtype=bool)
    if g.ndim == 1:
        g = g[:, None]
    change = np.flatnonzero(np.any(g[1:] != g[:-1], axis=1))  # change between frames c and c + 1
    return change[change > 0]


def extract_waypoints(
    config: np.ndarray, gripper_closed: np.ndarray | None, eta: float, max_duration: int = 32
) -> np.ndarray:
    """Minimal waypoint frame indices (sorted, excluding 0, including N-1) under the constraints above."""
    config, gripper_closed, D = _check(config, gripper_closed, eta, max_duration)
    N = config.shape[0]
    err = segment_errors(config, D)
    forced = forced_keyframes(gripper_closed)
    # A segment (s, e) may not strictly contain a forced keyframe: s >= last forced frame before e.
    last_forced = np.full(N, 0)
    if forced.size:
        marks = np.zeros(N, dtype=np.int64)
        marks[forced] = forced
        last_forced = np.maximum.accumulate(np.concatenate([[0], marks[:-1]]))  # largest forced f < e
    cost = np.full(N, np.iinfo(np.int64).max // 2, dtype=np.int64)
    cost[0] = 0
    back = np.zeros(N, dtype=np.int64)
    Ls = np.arange(1, D + 1)
    for e in range(1, N):
        s = e - Ls  # candidate starts, nearest first
        ok = (s >= max(last_forced[e], 0)) & (s >= 0)
        s, L = s[ok], Ls[ok]
        ok = err[L - 1, s] <= eta
        s = s[ok]
        c = cost[s]
        k = int(np.argmin(c))  # ties: the nearest start (argmin takes the first = shortest gap)
        cost[e], back[e] = c[k] + 1, s[k]
    wps = []
    e = N - 1
    while e > 0:
        wps.append(e)
        e = int(back[e])
    return np.asarray(wps[::-1], dtype=np.int64)


def waypoints_from_episode(
    config: np.ndarray,
    gripper_closed: np.ndarray,
    eta: float,
    max_duration: int = 32,
    frames: np.ndarray | None = None,
) -> list[Waypoint]:
    """Waypoints (q = config at the frame, g = gripper at the frame, duration = gap in steps) of a trajectory.

    ``frames`` reuses indices from ``extract_waypoints``; otherwise they are extracted here.
    """
    config, gripper_closed, D = _check(config, gripper_closed, eta, max_duration)
    if frames is None:
        frames = extract_waypoints(config, gripper_closed, eta, D)
    prev = np.concatenate([[0], frames[:-1]])
    return [
        Waypoint(q=config[e].copy(), gripper_closed=gripper_closed[e].copy(), duration=int(e - s))
        for s, e in zip(prev, frames, strict=True)
    ]


def max_segment_error(config: np.ndarray, frames: Sequence[int]) -> float:
    """Largest reconstruction error of the piecewise-linear interpolation through {0} ∪ frames."""
    config = np.asarray(config, dtype=np.float64)
    bounds = np.concatenate([[0], np.asarray(frames, dtype=np.int64)])
    worst = 0.0
    for s, e in zip(bounds[:-1], bounds[1:], strict=True):
        if e - s < 2:
            continue
        t = (np.arange(s + 1, e) - s) / (e - s)
        rec = config[s] + t[:, None] * (config[e] - config[s])
        worst = max(worst, float(np.linalg.norm(config[s + 1 : e] - rec, axis=1).max()))
    return worst


@dataclass
class SegmentStats:
    """Table 3B rows over a set of episodes."""

    n_episodes: int
    n_segments: int
    p50: float  # segment length, steps
    p95: float
    longest: int
    share_at_cap: float  # fraction of segments with length == D
    waypoints_per_episode_mean: float
    waypoints_per_episode_median: float
    max_duration: int

    def rows(self) -> list[tuple[str, str]]:
        return [
            ("episodes", f"{self.n_episodes}"),
            ("segments", f"{self.n_segments}"),
            ("segment length p50 / p95 (steps)", f"{self.p50:g} / {self.p95:g}"),
            ("longest segment (steps)", f"{self.longest}"),
            (f"segments at the cap D={self.max_duration}", f"{100 * self.share_at_cap:.1f}%"),
            ("waypoints per episode, mean / median",
             f"{self.waypoints_per_episode_mean:.1f} / {self.waypoints_per_episode_median:g}"),
        ]


def segment_stats(gaps_per_episode: Iterable[np.ndarray], max_duration: int = 32) -> SegmentStats:
    """Statistics of segment lengths (durations) over episodes; percentiles are of observed lengths."""
    gaps = [np.asarray(g, dtype=np.int64) for g in gaps_per_episode]
    if not gaps or sum(g.size for g in gaps) == 0:
        raise ValueError("segment_stats needs at least one episode with at least one segment")
    allg = np.concatenate(gaps)
    counts = np.array([g.size for g in gaps])
    return SegmentStats(
        n_episodes=len(gaps),
        n_segments=int(allg.size),
        p50=float(np.percentile(allg, 50, method="inverted_cdf")),
        p95=float(np.percentile(allg, 95, method="inverted_cdf")),
        longest=int(allg.max()),
        share_at_cap=float(np.mean(allg == max_duration)),
        waypoints_per_episode_mean=float(counts.mean()),
        waypoints_per_episode_median=float(np.median(counts)),
        max_duration=max_duration,
    )


def gaps(frames: np.ndarray) -> np.ndarray:
    """Segment lengths (= waypoint durations) of waypoint frames."""
    frames = np.asarray(frames, dtype=np.int64)
    return np.diff(np.concatenate([[0], frames]))
