"""Faithfulness and success metrics of the paper (§3 eq. 3, Table 4), pure functions with no sim and no ROS.

An executor is any function ``act(segment, waypoint, images, noise) -> (D, action_dim)`` (the real one wraps
``wayvla_core.policy.Executor.actions``; tests pass closures with known sensitivities). On a set of frozen
segments, with the flow noise ε fixed per segment:

    B          = med_i RMS(π(q; ε') − π(q; ε))                    noise baseline (ε' re-sampled)
    S(δ)       = med_i RMS(π(q + δ; ε) − π(q; ε)) / B             eq. 3 (endpoint erasure q̃ := s, duration d + 4)
    S_image    = med_i RMS(π(image swapped; ε) − π(q; ε))          absolute, main camera swapped with another segment's
    retention  = S_image / S_image of the suffix-conditioned model
    U          = SR(P) − SR(P̃)                                     closed loop, same seeds, q̃_i := s_i

RMS runs over the segment's executed steps (its first d_i, and only steps inside the demonstration, the action
mask) and the valid action dimensions, optionally divided per dimension by ``scale`` (e.g. the normalization
half-range, so radians and gripper metres weigh alike); the median runs over segments.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from wayvla_core.types import Waypoint

DURATION_DELTA = 4  # S_duration: d + 4 control steps, clipped to D


@dataclass
class FrozenSegment:
    """One expert segment held fixed for the interventions: o, ℓ, s_i, w_i (and where it came from)."""

    images: dict[str, np.ndarray]  # camera -> (H, W, 3) uint8
    instruction: str
    state: np.ndarray  # (action_dim,) s_i
    waypoint: Waypoint  # w_i = (q_i, g_i, d_i)
    action_mask: np.ndarray | None = None  # (D,) bool: steps inside the demonstration (None = all)
    episode: str = ""
    step: int = 0
    gripper_closed: np.ndarray | None = None  # (n_gripper,) commanded gripper state at s_i (None = from state)


ActFn = Callable[[FrozenSegment, Waypoint, dict[str, np.ndarray], np.ndarray], np.ndarray]


def executed_rms(a: np.ndarray, b: np.ndarray, d: int, action_mask: np.ndarray | None = None,
                 dims: np.ndarray | None = None, scale: np.ndarray | None = None) -> float:
    """RMS of ``a − b`` over the first ``d`` steps (within ``action_mask``) and the valid ``dims``."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"action chunks must be two (D, action_dim) arrays of one shape, got {a.shape} and {b.shape}")
    if not 1 <= int(d) <= a.shape[0]:
        raise ValueError(f"executed steps d must be in 1..{a.shape[0]}, got {d}")
    steps = np.arange(a.shape[0]) < int(d)
    if action_mask is not None:
        steps &= np.asarray(action_mask, dtype=bool).reshape(-1)[: a.shape[0]]
    cols = np.ones(a.shape[1], dtype=bool) if dims is None else np.asarray(dims, dtype=bool).reshape(-1)
    if cols.shape[0] != a.shape[1]:
        raise ValueError(f"dims mask has {cols.shape[0]} entries; the actions have {a.shape[1]} dimensions")
    if not steps.any() or not cols.any():
        raise ValueError("no executed step or no valid dimension to compare (empty action mask or dims)")
    diff = a - b
    if scale is not None:
        diff = diff / np.asarray(scale, dtype=np.float64).reshape(1, -1)
    sel = diff[steps][:, cols]
    return float(np.sqrt(np.mean(sel**2)))


def erase_endpoint(waypoint: Waypoint, state: np.ndarray) -> Waypoint:
    """q̃ := s (the segment's start configuration); gripper and duration unchanged."""
    n = np.asarray(waypoint.q).reshape(-1).shape[0]
    return replace(waypoint, q=np.asarray(state, dtype=np.float64).reshape(-1)[:n].copy())


def longer_duration(waypoint: Waypoint, horizon: int, delta: int = DURATION_DELTA) -> Waypoint:
    """d + delta, clipped to the expert horizon D."""
    return replace(waypoint, duration=int(min(int(waypoint.duration) + delta, horizon)))


def swap_camera(images: dict[str, np.ndarray], other: dict[str, np.ndarray], camera: str) -> dict[str, np.ndarray]:
    """``images`` with ``camera`` taken from ``other``."""
    if camera not in images or camera not in other:
        raise ValueError(f"camera {camera!r} is missing from the segment images ({sorted(images)})")
    return {**images, camera: other[camera]}


@dataclass
class Faithfulness:
    """Per-model open-loop figures (Table 4, left half), and the per-segment values behind the medians."""

    B: float
    S_endpoint: float  # ratio (x100 for the table's %)
    S_duration: float
    S_image: float  # absolute
    n_segments: int
    per_segment: dict[str, list[float]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def swap_partners(segments: Sequence[FrozenSegment]) -> list[int]:
    """For each segment, the index of another whose main image is swapped in: the next one from another episode
    (the next one at all when every segment comes from one episode)."""
    n = len(segments)
    out = []
    for i in range(n):
        js = [(i + k) % n for k in range(1, n)]
        other = [j for j in js if segments[j].episode != segments[i].episode]
        out.append((other or js or [i])[0])
    return out


def faithfulness(act: ActFn, segments: Sequence[FrozenSegment], noise: np.ndarray, noise_resampled: np.ndarray,
                 main_camera: str, horizon: int, dims: np.ndarray | None = None,
                 scale: np.ndarray | None = None, progress: Callable[[Iterable], Iterable] | None = None
                 ) -> Faithfulness:
    """B, S_endpoint, S_duration, S_image of ``act`` on ``segments``; ``noise``/``noise_resampled`` are (N, D, A)."""
    n = len(segments)
    if n == 0:
        raise ValueError("faithfulness needs at least one frozen segment")
    noise, noise2 = np.asarray(noise), np.asarray(noise_resampled)
    if noise.shape[0] != n or noise2.shape != noise.shape:
        raise ValueError(f"noise must be (N={n}, D, action_dim) twice; got {noise.shape} and {noise2.shape}")
    partners = swap_partners(segments)
    vals: dict[str, list[float]] = {"B": [], "endpoint": [], "duration": [], "image": []}
    it = range(n) if progress is None else progress(range(n))
    for i in it:
        seg, eps = segments[i], noise[i]
        wp, d, m = seg.waypoint, int(seg.waypoint.duration), seg.action_mask

        def rms(a, b, d=d, m=m):
            return executed_rms(a, b, d, m, dims, scale)

        base = act(seg, wp, seg.images, eps)
        vals["B"].append(rms(act(seg, wp, seg.images, noise2[i]), base))
        vals["endpoint"].append(rms(act(seg, erase_endpoint(wp, seg.state), seg.images, eps), base))
        vals["duration"].append(rms(act(seg, longer_duration(wp, horizon), seg.images, eps), base))
        swapped = swap_camera(seg.images, segments[partners[i]].images, main_camera)
        vals["image"].append(rms(act(seg, wp, swapped, eps), base))
    b = float(np.median(vals["B"]))
    ratio = (lambda x: float(np.median(x)) / b) if b > 0 else (lambda x: math.nan)
    return Faithfulness(B=b, S_endpoint=ratio(vals["endpoint"]), S_duration=ratio(vals["duration"]),
                        S_image=float(np.median(vals["image"])), n_segments=n, per_segment=vals)


def retention(s_image: float, s_image_reference: float) -> float:
    """S_image relative to the suffix-conditioned reference model (1.0 = same visual response)."""
    return float(s_image / s_image_reference) if s_image_reference > 0 else math.nan


# --- closed loop ---------------------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


def success_summary(episodes: Sequence[dict]) -> dict:
    """Success rate and failures by kind from per-episode dicts with ``success`` (bool) and ``failure`` (str|None)."""
    n = len(episodes)
    k = sum(bool(e["success"]) for e in episodes)
    kinds: dict[str, int] = {}
    for e in episodes:
        if not e["success"]:
            kind = e.get("failure") or "unknown"
            kinds[kind] = kinds.get(kind, 0) + 1
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_rate": k / n if n else math.nan,
            "success_ci95": [lo, hi], "failures": dict(sorted(kinds.items()))}


def utility(intact: Sequence[dict], erased: Sequence[dict]) -> dict:
    """U = SR(P) − SR(P̃) in percentage points, paired on seeds (both runs must cover the same seeds)."""
    a = {(e.get("task"), e["seed"]): bool(e["success"]) for e in intact}
    b = {(e.get("task"), e["seed"]): bool(e["success"]) for e in erased}
    if set(a) != set(b) or not a:
        raise ValueError("U needs the intact and the erased runs on the same, non-empty set of (task, seed)")
    n = len(a)
    sr, sr_e = sum(a.values()) / n, sum(b.values()) / n
    return {"SR_intact": 100 * sr, "SR_erased": 100 * sr_e, "U_pp": 100 * (sr - sr_e), "episodes": n,
            "lost": sum(a[s] and not b[s] for s in a), "gained": sum(b[s] and not a[s] for s in a)}
