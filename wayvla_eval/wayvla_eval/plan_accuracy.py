"""wayvla-plan-accuracy: does the planner read the scene? Its first plan for each evaluation (or tuning) seed
(decoded from the initial observation, as wayvla-eval decodes it) against the oracle plan, block by block, as TCP
position error, beside a layout-blind baseline: the oracle plans' mean over the seeds, block by block. And its layout
sensitivity: how far the plan moves when the same state comes with the images of another seed's scene.

A planner that uses the images beats the blind baseline and moves with the layout; one that continues its own
previous waypoints instead (the teacher-forcing shortcut) decodes one plan for every scene: sensitivity ~0.
Prints one ``name: value unit`` line per figure, the headline (error / blind, over blocks 1..) last.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from tqdm import tqdm

from wayvla_core.policy_spec import PolicySpecError, load_policy
from wayvla_core.policy_spec import parse as parse_spec
from wayvla_core.types import VALUE_BINS, Observation, Waypoint
from wayvla_eval.evaluate import episode_list
from wayvla_sim.rollout import oracle_waypoints


def tcp_poses(kin, waypoints, n_blocks: int) -> np.ndarray:
    """(n_blocks, 2, 4) TCP position (m) and closing yaw (rad; the fingers' closing direction about world z) of
    the first n_blocks waypoints, left and right arm; the last one repeats."""
    out = []
    for w in waypoints[:n_blocks]:
        poses = [kin.fk(np.asarray(w.q), s) for s in ("left", "right")]
        out.append([np.r_[T.translation, np.arctan2(T.rotation[1, 1], T.rotation[0, 1])] for T in poses])
    while len(out) < n_blocks:
        out.append(out[-1])
    return np.asarray(out)


def yaw_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| (rad) modulo a half turn, under which a parallel gripper closes the same way: in [0, pi/2]."""
    return np.abs(np.angle(np.exp(2j * (a - b))) / 2)


def first_plans(spec: str, episodes: list[tuple[str, int]], image_size: int = 224, progress: bool = True,
                value_bins: str = "mode") -> dict:
    """Per episode: the oracle's, the policy's and the swapped-images plan's TCP positions, (E, M, 2, 3) each."""
    from wayvla_sim.scripted import kinematics
    from wayvla_sim.sim import DualArmSim

    planner, _, info = load_policy(spec)
    planner.value_bins = value_bins
    cams = tuple(planner.model.cfg.cameras)
    M, n, kin = planner.profile.max_blocks, planner.profile.n_config, kinematics()
    sim = DualArmSim(image_size, cameras=cams)
    scenes = []
    for task, seed in tqdm(episodes, desc="scenes", disable=not progress):
        instruction = sim.reset(task, seed)
        images = {c: sim.render(c) for c in cams}
        scenes.append((task, instruction, images, sim.joint_positions(), oracle_waypoints(sim, task, planner.profile)))
    oracle, policy, swapped = [], [], []
    for k, (task, instruction, images, state, wps) in enumerate(tqdm(scenes, desc="plans", disable=not progress)):
        other = next((s for s in scenes[k + 1:] + scenes[:k] if s[0] == task), None)
        plan = planner.plan(Observation(images, state, instruction))
        oracle.append(tcp_poses(kin, wps, M))
        hold = [Waypoint(state[:n], np.zeros(planner.profile.n_gripper, bool), 1)]  # an empty plan: stay put
        policy.append(tcp_poses(kin, plan.waypoints or hold, M))
        if other is not None:
            alt = planner.plan(Observation(other[2], state, instruction))
            swapped.append(tcp_poses(kin, alt.waypoints or hold, M))
    return {"oracle": np.asarray(oracle), "policy": np.asarray(policy), "swapped": np.asarray(swapped),
            "info": info, "tasks": [s[0] for s in scenes]}


def accuracy(res: dict) -> dict:
    """Per-block median position errors (m) and closing-yaw errors (rad) of the worse arm, the blind baseline's,
    layout sensitivity (m) and the headline ratio (positions)."""
    oracle, policy, tasks = res["oracle"], res["policy"], np.asarray(res["tasks"])
    blind = np.empty_like(oracle)
    for t in set(tasks.tolist()):  # the blind plan: the task's mean oracle plan (yaws averaged modulo a half turn)
        sel = oracle[tasks == t]
        blind[tasks == t, ..., :3] = sel[..., :3].mean(0, keepdims=True)
        blind[tasks == t, ..., 3] = np.angle(np.exp(2j * sel[..., 3]).mean(0, keepdims=True)) / 2
    err = np.linalg.norm(policy[..., :3] - oracle[..., :3], axis=-1).max(-1)  # (E, M): the worse arm
    err_blind = np.linalg.norm(blind[..., :3] - oracle[..., :3], axis=-1).max(-1)
    out = {"error_m": np.median(err, 0), "blind_m": np.median(err_blind, 0),
           "yaw_rad": np.median(yaw_error(policy[..., 3], oracle[..., 3]).max(-1), 0),
           "yaw_blind_rad": np.median(yaw_error(blind[..., 3], oracle[..., 3]).max(-1), 0),
           "ratio": float(np.median(err[:, 1:]) / max(np.median(err_blind[:, 1:]), 1e-9))}
    if len(res["swapped"]) == len(policy):
        moved = np.linalg.norm(res["swapped"][..., :3] - policy[..., :3], axis=-1).max(-1)
        out["sensitivity_m"] = float(np.median(moved[:, 1:]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wayvla-plan-accuracy", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True,
                    help="policy spec: a checkpoint directory, '' (bundled) or random:<config>[:mode]")
    ap.add_argument("--task", nargs="+", default=["pepper_banana"], help="task name(s), or 'all'")
    ap.add_argument("--seeds", type=int, default=20, help="the first N of each task's evaluation seeds (>= 2)")
    ap.add_argument("--seed-start", type=int, default=None,
                    help="N tuning seeds from this one instead of the evaluation seeds")
    ap.add_argument("--image-size", type=int, default=224, help="rendered camera size, px (the demos' size)")
    ap.add_argument("--value-bins", default="mode", choices=VALUE_BINS,
                    help="the planner's greedy value bins: the most probable (argmax) or the median")
    a = ap.parse_args(argv)
    try:
        parse_spec(a.checkpoint)
    except PolicySpecError as e:
        ap.error(f"--checkpoint: {e}")
    if a.seeds < 2:
        ap.error("--seeds must be >= 2: the baselines compare scenes")
    from wayvla_sim.tasks import TASKS

    tasks = list(TASKS) if a.task == ["all"] else a.task
    res = first_plans(a.checkpoint, episode_list(tasks, a.seeds, a.seed_start), a.image_size,
                      progress=sys.stderr.isatty(), value_bins=a.value_bins)
    acc = accuracy(res)
    print(f"wayvla-plan-accuracy: {a.checkpoint} ({res['info'].config}, {res['info'].decoder}); first plans of "
          f"{len(res['policy'])} scenes ({', '.join(tasks)}, value bins {a.value_bins}) against the oracle plans")
    for k, (e, b) in enumerate(zip(acc["error_m"], acc["blind_m"], strict=True)):
        print(f"block {k} TCP error: {100 * e:.1f} cm (layout-blind mean plan: {100 * b:.1f} cm)")
    for k, (e, b) in enumerate(zip(acc["yaw_rad"], acc["yaw_blind_rad"], strict=True)):
        print(f"block {k} closing-yaw error: {np.degrees(e):.1f} deg (layout-blind mean plan: {np.degrees(b):.1f} deg)")
    if "sensitivity_m" in acc:
        print(f"layout sensitivity (plan moved by another scene's images): {100 * acc['sensitivity_m']:.1f} cm")
    print(f"first plan error / layout-blind error: {acc['ratio']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
