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

Gaps of 1 have zero error, so a solution always exists. Cost: O(N·D²·n) in batched Gram matrices, plus an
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


def segment_errors(config: np.ndarray, max_duration: int, chunk: int = 2048) -> np.ndarray:
    """err[L - 1, s] = reconstruction error of segment (s, s + L) for L = 1..D (inf where s + L >= N).

    With y_t = x_{s+t} - x_s and m = t / L, the squared error of frame t is
    |y_t|^2 - 2 m y_t·y_L + m^2 |y_L|^2, so one Gram matrix Y Yᵀ (D x D) per start s gives every segment
    starting at s: O(N·D²·n) in a batched matmul instead of a Python loop over segments and frames.
    """
    N = config.shape[0]
    D = int(max_duration)
    pad = np.concatenate([config, np.repeat(config[-1:], D, axis=0)])  # (N + D, n)
    win = np.lib.stride_tricks.sliding_window_view(pad, D + 1, axis=0)  # (N, n, D + 1) view
    i = np.arange(D)[:, None]  # interior frame t = i + 1
    j = np.arange(D)[None, :]  # segment length L = j + 1
    m = (i + 1) / (j + 1)  # (D, D)
    interior = i < j
    err = np.empty((N, D))
    for a in range(0, N, chunk):
        w = win[a : a + chunk]
        Y = np.swapaxes(w[:, :, 1:] - w[:, :, :1], 1, 2)  # (S, D, n): y_{t} for t = 1..D
        G = Y @ np.swapaxes(Y, 1, 2)  # (S, D, D)
        diag = np.einsum("sii->si", G)  # (S, D) |y_t|^2
        e2 = diag[:, :, None] - 2.0 * m * G + m**2 * diag[:, None, :]  # (S, i, j)
        e2 = np.where(interior, e2, 0.0).max(axis=1)  # (S, D) max over the interior frames
        err[a : a + chunk] = np.sqrt(np.clip(e2, 0.0, None))
    s = np.arange(N)[:, None]
    err[s + j + 1 > N - 1] = np.inf  # segment end beyond the last frame
    return err.T.copy()


def _exact_errors(config: np.ndarray, s: np.ndarray, L: np.ndarray, max_duration: int) -> np.ndarray:
    """Direct (cancellation-free) errors of segments (s_k, s_k + L_k), vectorized over k."""
    t = np.arange(1, max_duration)[None, :]  # (1, D-1) interior offsets
    inside = t < L[:, None]  # (K, D-1)
    idx = np.minimum(s[:, None] + t, config.shape[0] - 1)
    a, b = config[s], config[s + L]  # (K, n)
    rec = a[:, None, :] + (t / L[:, None])[:, :, None] * (b - a)[:, None, :]
    d = np.linalg.norm(config[idx] - rec, axis=2)  # (K, D-1)
    return np.where(inside, d, 0.0).max(axis=1, initial=0.0)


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
    # The Gram form loses ~1e-8 absolute to cancellation: re-decide comparisons that close to eta exactly.
    Li, si = np.nonzero(np.isfinite(err) & (np.abs(err - eta) <= 1e-6))
    if Li.size:
        err[Li, si] = _exact_errors(config, si, Li + 1, D)
    forced = forced_keyframes(gripper_closed)
    # A segment (s, e) may not strictly contain a forced keyframe: s >= last forced frame before e.
    last_forced = np.full(N, 0)
    if forced.size:
        marks = np.zeros(N, dtype=np.int64)
        marks[forced] = forced
        last_forced = np.maximum.accumulate(np.concatenate([[0], marks[:-1]]))  # largest forced f < e
    # feasible[e, L - 1]: segment (e - L, e) is within eta and crosses no forced keyframe.
    e_idx = np.arange(N)[:, None]
    start = e_idx - np.arange(1, D + 1)[None, :]  # (N, D)
    feasible = (start >= last_forced[:, None]) & (start >= 0)
    feasible &= err[np.arange(D)[None, :], np.clip(start, 0, None)] <= eta
    starts = [np.flatnonzero(row) for row in feasible]  # L - 1 of the feasible segments, nearest start first
    cost = [0] * N
    back = [0] * N
    for e in range(1, N):
        best, arg = N + 1, e - 1
        for Lm1 in starts[e].tolist():
            c = cost[e - Lm1 - 1]
            if c < best:  # strict: ties keep the nearest start (shortest gap)
                best, arg = c, e - Lm1 - 1
        cost[e], back[e] = best + 1, arg
    wps = []
    e = N - 1
    while e > 0:
        wps.append(e)
        e = back[e]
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
