"""Benchmark: AWE waypoint extraction on a 634-step, 14-joint synthetic episode (the paper's Fig. 3 size).

Side by side: the vectorized DP of wayvla_core.waypoints and a naive per-segment reference loop (the O(N·D·D)
Python error loop the issue rules out; its waypoint count is checked equal). Prints `name: value unit` lines,
the headline (vectorized median) last.

    python bench/waypoint_extraction.py [--repeats 30]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from wayvla_core.waypoints import extract_waypoints, forced_keyframes, gaps


def synthetic_episode(n: int = 634, dof: int = 14, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Smooth joint motion through random via-points (min-jerk-like blends) with four gripper transitions."""
    rng = np.random.default_rng(seed)
    knots = np.sort(rng.choice(np.arange(10, n - 10), size=30, replace=False))
    knots = np.concatenate([[0], knots, [n - 1]])
    vals = np.cumsum(rng.normal(scale=0.25, size=(len(knots), dof)), axis=0)
    t = np.arange(n)
    x = np.stack([np.interp(t, knots, vals[:, j]) for j in range(dof)], axis=1)
    kernel = np.hanning(15)
    kernel /= kernel.sum()
    x = np.stack([np.convolve(np.pad(x[:, j], 7, mode="edge"), kernel, mode="valid") for j in range(dof)], axis=1)
    g = np.zeros((n, 2), bool)
    g[150:400, 0] = True
    g[220:520, 1] = True
    return x, g


def naive_extract(x: np.ndarray, g: np.ndarray, eta: float, D: int) -> int:
    """Reference DP with a Python loop over segments and frames; returns the waypoint count."""
    N = len(x)
    forced = set(forced_keyframes(g).tolist())
    cost = [0] + [10**9] * (N - 1)
    for e in range(1, N):
        for s in range(e - 1, max(-1, e - D - 1), -1):
            if any(f > s for f in forced if f < e):
                break
            err = 0.0
            for t in range(s + 1, e):
                rec = x[s] + (t - s) / (e - s) * (x[e] - x[s])
                err = max(err, float(np.linalg.norm(x[t] - rec)))
            if err <= eta:
                cost[e] = min(cost[e], cost[s] + 1)
    return cost[N - 1]


def timed(fn, repeats: int) -> np.ndarray:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return np.array(out) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--naive-repeats", type=int, default=3)
    args = ap.parse_args()
    x, g = synthetic_episode()
    eta, D = 0.015, 32
    frames = extract_waypoints(x, g, eta, D)
    assert naive_extract(x, g, eta, D) == len(frames), "naive reference disagrees on the waypoint count"
    fast = timed(lambda: extract_waypoints(x, g, eta, D), args.repeats)
    slow = timed(lambda: naive_extract(x, g, eta, D), args.naive_repeats)
    gp = gaps(frames)
    print(f"episode: {len(x)} steps x {x.shape[1]} joints, eta {eta} rad, D {D}")
    print(f"waypoints: {len(frames)} count")
    print(f"segments_at_cap: {int(np.sum(gp == D))} count")
    print(f"naive_loop_median: {np.median(slow):.1f} ms (min {slow.min():.1f}, max {slow.max():.1f}, n={len(slow)})")
    print(f"speedup_vs_naive: {np.median(slow) / np.median(fast):.0f} x")
    print(f"extraction_p10_p90: {np.percentile(fast, 10):.2f} / {np.percentile(fast, 90):.2f} ms")
    print(f"extraction_median: {np.median(fast):.2f} ms (n={len(fast)})")


if __name__ == "__main__":
    main()
