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


def render_layouts(sim: object, task: str, seeds: list[int], size: int, jpeg_quality: int,
                   progress: bool = True) -> tuple[np.ndarray, list[str]]:
    """(images [N, size, size, 3] uint8 of the first camera, objects JSON per seed)."""
    images, objects = np.zeros((len(seeds), size, size, 3), np.uint8), []
    for i, seed in enumerate(tqdm(seeds, desc=f"{task} layouts", unit="layout", disable=not progress)):
        sim.reset(task, seed)
        rgb = sim.render(CAMERAS[0])
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise RuntimeError(f"JPEG encoding of {task} seed {seed} failed")
        images[i] = decode_resize(jpeg.tobytes(), (size, size))
        objects.append(json.dumps(scene_layout(sim)))
    return images, objects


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
