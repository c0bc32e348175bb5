"""`wayvla-waypoints`: waypoint statistics over demonstration bags, and the Fig. 3(a) picture of one episode.

    wayvla-waypoints stats DIR [--profile dual_arm] [--eta 0.015] [--max-duration 32] [--per-episode] [--json]
    wayvla-waypoints plot EPISODE --out fig.png [--camera external]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from wayvla_core.profiles import get_profile, profile_names


def _load(path: Path, profile, cameras=()):
    from wayvla_core.data.episode import load_episode

    return load_episode(path, profile, cameras=cameras)


def cmd_stats(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from wayvla_core.data.episode import find_episodes
    from wayvla_core.data.windows import episode_waypoint_frames
    from wayvla_core.waypoints import gaps, segment_stats

    profile = get_profile(args.profile)
    D = args.max_duration or profile.max_duration
    bags = find_episodes(args.dir)
    if not bags:
        print(f"error: no episode bags (directories with metadata.yaml) under {args.dir}", file=sys.stderr)
        return 1
    per_ep = []
    for bag in tqdm(bags, desc="episodes", disable=args.json or len(bags) < 3, file=sys.stderr):
        ep = _load(bag, profile)
        g = gaps(episode_waypoint_frames(ep, profile, args.eta, D))
        per_ep.append((bag.name, ep.n_steps, g))
    st = segment_stats([g for _, _, g in per_ep], D)
    if args.json:
        out = {"eta": args.eta or profile.eta, "profile": profile.name, **st.__dict__}
        if args.per_episode:
            out["episodes"] = [{"episode": n, "steps": s, "waypoints": int(len(g)), "at_cap": int(np.sum(g == D))}
                               for n, s, g in per_ep]
        print(json.dumps(out, indent=1))
        return 0
    print(f"waypoint statistics: {args.dir} ({profile.name}, eta {args.eta or profile.eta}, D {D})")
    if args.per_episode:
        for name, steps, g in per_ep:
            print(f"  {name}: {steps} steps -> {len(g)} waypoints, p50 {np.median(g):g}, {int(np.sum(g == D))} at cap")
    width = max(len(k) for k, _ in st.rows())
    for k, v in st.rows():
        print(f"{k:<{width}}  {v}")
    return 0


def _shot_label(j: int, f: int, shots: list[int], grip: np.ndarray, profile) -> str:
    if j == 0:
        return "start"
    if j == len(shots) - 1:
        return "end"
    changed = np.flatnonzero(grip[f] != grip[f + 1])
    return ", ".join(f"{profile.gripper_names[k].replace('_gripper', '')} {'grasp' if grip[f + 1, k] else 'release'}"
                     for k in changed)


def plot_episode(ep, profile, frames: np.ndarray, out: Path, camera: str | None = None) -> Path:
    """Fig. 3(a): key frames, joint curves with waypoint cuts and gripper transitions, (q, g, d) blocks."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from wayvla_core.data.windows import episode_trajectory
    from wayvla_core.waypoints import forced_keyframes, gaps

    traj, grip = episode_trajectory(ep, profile)
    N, D = ep.n_steps, profile.max_duration
    g = gaps(frames)
    bounds = np.concatenate([[0], frames])
    forced = forced_keyframes(grip)
    n_arm = profile.n_config // 2 if profile.n_gripper == 2 else profile.n_config
    arms = [("left arm", slice(0, n_arm)), ("right arm", slice(n_arm, profile.n_config))] if profile.n_gripper == 2 \
        else [("configuration", slice(0, profile.n_config))]
    camera = camera or (ep.camera_names[0] if ep.camera_names else None)
    shots = [0, *forced.tolist(), N - 1] if camera and ep.jpeg.get(camera) else []
    rows = [1.5] * bool(shots) + [2.2] * len(arms) + [0.9]
    fig = plt.figure(figsize=(14, sum(rows) + 0.9), dpi=110)
    gs = fig.add_gridspec(len(rows), 1, height_ratios=rows, hspace=0.25)
    r = 0
    if shots:
        sub = gs[0].subgridspec(1, len(shots), wspace=0.05)
        for j, f in enumerate(shots):
            ax = fig.add_subplot(sub[j])
            step = min(f, N - 1)
            rgb = cv2.imdecode(np.frombuffer(ep.jpeg[camera][ep.image_index[camera][step]], np.uint8),
                               cv2.IMREAD_COLOR)[..., ::-1]
            ax.imshow(rgb)
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(f"{_shot_label(j, f, shots, grip, profile)} (step {step})", fontsize=8)
        r = 1
    t = np.arange(N + 1)
    centered = traj - traj.mean(axis=0)
    span = np.abs(centered).max() * 1.1 + 1e-9
    share = None
    cmap = plt.get_cmap("tab10")
    for a, (title, sl) in enumerate(arms):
        ax = fig.add_subplot(gs[r + a], sharex=share)
        share = share or ax
        for j, col in enumerate(range(sl.start, sl.stop)):
            ax.plot(t, centered[:, col], lw=1.1, color=cmap(j % 10), label=profile.config_names[col])
        for f in frames:
            ax.axvline(f, color="0.55", lw=0.6, ls="-", zorder=0)
        for s, e in zip(bounds[:-1], bounds[1:], strict=True):  # brackets over segments at the cap
            if e - s == D:
                ax.annotate("", xy=(s, span * 0.93), xytext=(e, span * 0.93),
                            arrowprops=dict(arrowstyle="|-|", color="crimson", lw=1.2, mutation_scale=3))
                ax.text((s + e) / 2, span * 0.97, f"D={D}", color="crimson", ha="center", va="bottom", fontsize=7)
        for f in forced:  # transitions: which gripper changes between frames f and f + 1
            for k in np.flatnonzero(grip[f] != grip[f + 1]):
                if profile.n_gripper == 2 and k != a:
                    continue
                kind = "g" if grip[f + 1, k] else "r"
                ys = centered[f, sl]
                y = float(ys[np.argmax(np.abs(ys))])
                ax.plot([f], [y], "o", ms=15, mfc="white", mec="darkorange", mew=2, zorder=5)
                ax.text(f, y, kind, ha="center", va="center", fontsize=9, color="darkorange", weight="bold", zorder=6)
        ax.set_ylim(-span, span * 1.12)
        ax.set_ylabel(f"{title}\n(centered, rad)", fontsize=9)
        ax.legend(loc="center left", bbox_to_anchor=(1.002, 0.5), fontsize=7, frameon=False,
                  handlelength=1.2, ncol=1)
        ax.tick_params(labelbottom=False)
        if a == 0:
            ax.set_title(f"{ep.name}: {N} steps ({N / ep.control_hz:.1f} s) -> {len(frames)} waypoints, "
                         f"{int(np.sum(g == D))} segments capped at D={D}, {len(forced)} gripper transitions; "
                         f"eta {profile.eta}", fontsize=10)
    ax = fig.add_subplot(gs[-1], sharex=share)
    for i, (s, e) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        closed = grip[e]
        color = "#4c72b0" if not closed.any() else "#55a868" if closed.all() else "#8172b2"
        ax.add_patch(Rectangle((s + 0.15, 0.1), e - s - 0.3, 0.8, fc=color, ec="white", lw=0.5))
        if e - s >= 4:
            ax.text((s + e) / 2, 0.5, str(e - s), ha="center", va="center", fontsize=7, color="white")
        del i
    end_w = max(4.0, 0.025 * N)
    ax.add_patch(Rectangle((N + 0.5, 0.1), end_w, 0.8, fc="darkorange", ec="white"))
    ax.text(N + 0.5 + end_w / 2, 0.5, "d=0", ha="center", va="center", fontsize=7, color="white", weight="bold")
    ax.set_xlim(-1, N + end_w + 2)
    ax.set_ylim(0, 1)
    ax.set_yticks([])
    ax.set_xlabel("control step")
    ax.set_ylabel("blocks\n(q, g, d)", fontsize=9)
    handles = [Rectangle((0, 0), 1, 1, fc=c) for c in ("#4c72b0", "#8172b2", "#55a868", "darkorange")]
    ax.legend(handles, ["grippers open", "one closed", "both closed", "end of plan"], loc="center left",
              bbox_to_anchor=(1.002, 0.5), fontsize=7, frameon=False)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def cmd_plot(args: argparse.Namespace) -> int:
    from wayvla_core.data.windows import episode_waypoint_frames

    profile = get_profile(args.profile)
    ep = _load(Path(args.episode), profile, cameras=None if args.camera is None else (args.camera,))
    if args.eta is not None:
        from dataclasses import replace

        profile = replace(profile, eta=args.eta)
    frames = episode_waypoint_frames(ep, profile)
    out = plot_episode(ep, profile, frames, Path(args.out), args.camera)
    print(f"wrote {out}: {ep.n_steps} steps -> {len(frames)} waypoints")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wayvla-waypoints", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("stats", "plot"):
        p = sub.add_parser(name)
        p.add_argument("--profile", default="dual_arm", choices=profile_names())
        p.add_argument("--eta", type=float, default=None, help="error threshold (default: the profile's)")
        if name == "stats":
            p.add_argument("dir", type=Path, help="directory of episode bags")
            p.add_argument("--max-duration", type=int, default=None, help="D (default: the profile's, 32)")
            p.add_argument("--per-episode", action="store_true")
            p.add_argument("--json", action="store_true")
        else:
            p.add_argument("episode", type=Path, help="one episode bag directory")
            p.add_argument("--out", type=Path, required=True, help="PNG to write")
            p.add_argument("--camera", default=None, help="camera for the key-frame row (default: the first)")
    args = ap.parse_args(argv)
    try:
        return cmd_stats(args) if args.cmd == "stats" else cmd_plot(args)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
