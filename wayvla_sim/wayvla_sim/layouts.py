"""`wayvla-sim-layouts`: many labelled scene layouts, one camera frame each, for the planner's vision read-out.

    wayvla-sim-layouts --task pepper_banana pepper_swap --count 8000 --seed-start 30000 --out data/layouts.npz

A demonstration costs 2-3 s and shows one layout; a layout alone (a reset and one render) costs ~20 ms. The
planner's vision encoder, trained on the layouts of ~1,500 demos, memorizes them (its object read-out is 4x
worse on new layouts than on trained ones); ``wayvla-train --object-frames-pool`` draws its extra labelled
frames from these instead, so that the encoder learns to localize rather than to recognize.

Each entry is a reset of the task on one seed, the robot at its reset pose (the pose of every first plan),
rendered by the first camera exactly as the demos' frames reach training: rendered at ``--image-size``,
JPEG-encoded at ``--jpeg-quality``, decoded and resized to ``--size`` (``decode_resize``). The file holds
``images`` [N, size, size, 3] uint8, ``tasks``, ``seeds`` and ``objects`` (each the JSON of the layout's
``scene_layout``: in ``objects.json``'s format, every object a plan must find, then the goals: boxes, plates'
or compartments' centres; positions, yaws and yaw symmetries).

With ``--plans`` each entry is also a first planner window, the one a demo of that seed starts with: every camera
of ``--cameras`` (the model's, same pixels as above) in ``plan_images`` [N, C, size, size, 3], the instruction, the
reset state, and the scripted expert's plan from it (its first ``max_blocks`` waypoints, extracted as the demos'
are, and how many it has); ``objects`` is then the layout's ``objects.json`` (the named targets and each arm's).
A demo teaches the planner one layout's first plan for 2-3 s; this ~0.4 s, so that the first block, which decides
the object each arm goes for, is learned on thousands of layouts instead of memorized on a hundred
(``wayvla-train --reset-plans``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from wayvla_core.data.dataset import decode_resize
from wayvla_core.data.layouts import save_layouts
from wayvla_sim.bagio import CAMERAS
from wayvla_sim.demos import scene_layout


def demo_pixels(rgb: np.ndarray, size: int, jpeg_quality: int, what: str) -> np.ndarray:
    """A render as a demo's frame reaches training: JPEG-encoded, decoded, resized to ``size``."""
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError(f"JPEG encoding of {what} failed")
    return decode_resize(jpeg.tobytes(), (size, size))


def render_layouts(sim: object, task: str, seeds: list[int], size: int, jpeg_quality: int,
                   progress: bool = True) -> tuple[np.ndarray, list[str]]:
    """(images [N, size, size, 3] uint8 of the first camera, objects JSON per seed)."""
    images, objects = np.zeros((len(seeds), size, size, 3), np.uint8), []
    for i, seed in enumerate(tqdm(seeds, desc=f"{task} layouts", unit="layout", disable=not progress)):
        sim.reset(task, seed)
        images[i] = demo_pixels(sim.render(CAMERAS[0]), size, jpeg_quality, f"{task} seed {seed}")
        objects.append(json.dumps(scene_layout(sim)))
    return images, objects


def render_plans(task: str, seeds: list[int], size: int, image_size: int, jpeg_quality: int,
                 cameras: tuple[str, ...], progress: bool = True) -> dict:
    """Per seed the first camera's frame, ``cameras``' frames, the instruction, the reset state, the scripted
    expert's first plan and objects.json (targets and ``arm_objects``): the arrays of one task's ``--plans``
    entries (keys as ``wayvla_core.data.layouts.PLAN_KEYS``; its own sim, so that workers can run it)."""
    from wayvla_core.profiles import get_profile
    from wayvla_sim.demos import arm_objects, object_layout
    from wayvla_sim.rollout import command_waypoints, expert_commands
    from wayvla_sim.scripted import PlanError
    from wayvla_sim.sim import DualArmSim

    p = get_profile("dual_arm")
    n, M, N = p.n_config, p.max_blocks, len(seeds)
    rendered = tuple(dict.fromkeys((CAMERAS[0], *cameras)))  # the pool's first camera, then the model's
    sim = DualArmSim(image_size=image_size, cameras=rendered)
    out = {"images": np.zeros((N, size, size, 3), np.uint8),
           "plan_images": np.zeros((N, len(cameras), size, size, 3), np.uint8),
           "instructions": [], "objects": [], "states": np.zeros((N, p.action_dim)),
           "plan_q": np.zeros((N, M, n)), "plan_gripper": np.zeros((N, M, p.n_gripper), bool),
           "plan_duration": np.zeros((N, M), np.int64), "plan_waypoints": np.zeros(N, np.int64)}
    for i, seed in enumerate(tqdm(seeds, desc=f"{task} plans", unit="layout", disable=not progress)):
        out["instructions"].append(sim.reset(task, seed))
        what = f"{task} seed {seed}"
        frames = {c: demo_pixels(sim.render(c), size, jpeg_quality, what) for c in rendered}
        out["images"][i] = frames[CAMERAS[0]]
        out["plan_images"][i] = np.stack([frames[c] for c in cameras])
        state = sim.joint_positions()
        try:
            cmds = expert_commands(sim, task)  # from the reset poses: the demo's commands of this seed
        except PlanError as e:  # a layout no demo can show either
            raise PlanError(f"{what}: the scripted expert has no plan ({e}); pick other seeds") from None
        wps = command_waypoints(state, cmds, p)
        out["states"][i] = state
        out["plan_waypoints"][i] = len(wps)
        for b, w in enumerate(wps[:M]):
            out["plan_q"][i, b], out["plan_gripper"][i, b], out["plan_duration"][i, b] = (
                w.q, w.gripper_closed, w.duration)
        objects = object_layout(sim)
        out["objects"].append(json.dumps(dict(objects, arm_objects=arm_objects(objects, cmds))))
    sim.close()
    return out


def _plans_job(args: tuple) -> dict:
    return render_plans(*args, progress=False)


def write_plans(a: argparse.Namespace, seeds: list[int]) -> int:
    """``--plans``: every task's entries, ``--workers`` processes each rendering a share of the seeds."""
    from concurrent.futures import ProcessPoolExecutor

    from wayvla_core.data.layouts import save_plans

    chunks = [(t, seeds[k::a.workers]) for t in a.task for k in range(a.workers) if seeds[k::a.workers]]
    jobs = [(t, s, a.size, a.image_size, a.jpeg_quality, tuple(a.cameras)) for t, s in chunks]
    with ProcessPoolExecutor(a.workers) as pool:
        parts = list(tqdm(pool.map(_plans_job, jobs), total=len(jobs), desc="plans", unit="share"))
    order = np.lexsort(([s for _, ss in chunks for s in ss], [a.task.index(t) for t, ss in chunks for _ in ss]))
    cat = {k: (np.concatenate([q[k] for q in parts]) if isinstance(parts[0][k], np.ndarray)
               else np.array([x for q in parts for x in q[k]]))[order] for k in parts[0]}
    tasks = np.array([t for t, ss in chunks for _ in ss])[order]
    seed_col = np.array([s for _, ss in chunks for s in ss], np.int64)[order]
    save_plans(a.out, tasks=tasks, seeds=seed_col, cameras=np.array(a.cameras), **cat)
    return len(seed_col)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="wayvla-sim-layouts", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", nargs="+", required=True, help="task name(s)")
    ap.add_argument("--count", type=int, required=True, help="layouts per task (consecutive seeds)")
    ap.add_argument("--seed-start", type=int, required=True,
                    help="first seed (outside every task's evaluation seeds, and best outside the demos')")
    ap.add_argument("--out", type=Path, required=True, help="output .npz file")
    ap.add_argument("--size", type=int, default=56, help="stored image size, px (the config's image_size)")
    ap.add_argument("--image-size", type=int, default=224, help="rendered size, px (the demos' camera size)")
    ap.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality, 1..100 (the demos')")
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    ap.add_argument("--plans", action="store_true",
                    help="also each layout's first planner window: --cameras' frames, instruction, state, plan")
    ap.add_argument("--cameras", nargs="+", default=list(CAMERAS[:2]), metavar="CAMERA",
                    help="with --plans: the cameras the model is fed, in its order (default: external left_wrist)")
    ap.add_argument("--workers", type=int, default=1, help="with --plans: processes rendering the layouts")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    from wayvla_sim.sim import TASKS, DualArmSim

    def fail(msg: str) -> int:
        print(f"wayvla-sim-layouts: error: {msg}", file=sys.stderr)
        return 2

    unknown = [t for t in a.task if t not in TASKS]
    if unknown:
        return fail(f"unknown task(s) {unknown}; choose from {list(TASKS)}")
    if a.count < 1 or a.seed_start < 0:
        return fail("--count must be >= 1 and --seed-start >= 0")
    if not (8 <= a.size <= a.image_size <= 1024 and 1 <= a.jpeg_quality <= 100):
        return fail("need 8 <= --size <= --image-size <= 1024 and --jpeg-quality in [1, 100]")
    if a.out.suffix != ".npz":
        return fail(f"--out {a.out} must end in .npz")
    if a.out.exists() and not a.overwrite:
        return fail(f"{a.out} exists; pass --overwrite to replace it")
    seeds = list(range(a.seed_start, a.seed_start + a.count))
    for t in a.task:
        ev = {int(s) for s in TASKS[t].eval_seeds}
        clash = sorted(set(seeds) & ev)
        if clash:
            return fail(f"seeds {clash[:5]} are evaluation seeds of {t} ({min(ev)}..{max(ev)}); a layout of the "
                        "benchmark in training leaks it. Pick --seed-start / --count outside that range")
    if a.plans:
        bad = [c for c in a.cameras if c not in CAMERAS]
        if bad or len(set(a.cameras)) != len(a.cameras) or a.workers < 1:
            return fail(f"--cameras {' '.join(a.cameras)}: each once, of {', '.join(CAMERAS)}; --workers >= 1")
        n = write_plans(a, seeds)
        print(f"wayvla-sim-layouts: {n} layouts with their first plans ({', '.join(a.task)}; seeds {seeds[0]}.."
              f"{seeds[-1]}; cameras {', '.join(a.cameras)}) at {a.size} px in {a.out}")
        return 0
    sim = DualArmSim(image_size=a.image_size, cameras=CAMERAS[:1])
    parts = [render_layouts(sim, t, seeds, a.size, a.jpeg_quality) for t in a.task]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    save_layouts(a.out, np.concatenate([p[0] for p in parts]), [t for t in a.task for _ in seeds],
                 seeds * len(a.task), [o for p in parts for o in p[1]])
    print(f"wayvla-sim-layouts: {a.count * len(a.task)} layouts ({', '.join(a.task)}; seeds {seeds[0]}.."
          f"{seeds[-1]}) at {a.size} px in {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
