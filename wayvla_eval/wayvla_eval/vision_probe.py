"""`wayvla-vision-probe`: which vision front end can read the three tasks' scenes, measured.

    wayvla-vision-probe --config small small_conv --per-task 600 --steps 400

Renders ``--per-task`` labelled layouts of each task (``wayvla-sim-layouts``' frames: the external camera at the
reset pose, JPEG and resized as training sees them; labels from ``scene_layout``: every object a plan must find,
then every goal), holds out every fifth, and for each config trains a fresh copy of its encoder with a linear
read-out of the flattened tokens (the training read-out's: positions in dm, (cos n*yaw, sin n*yaw)) for the same
steps, batch and seed. Prints, per config and task, on the held-out layouts: the objects' and the goals' position
error (cm, RMS) beside a layout-blind guess (the training mean), and the yaw error (squared error of the (cos,
sin) pair over the blind guess's: 0 exact, 1 blind). The goals of shelf_placement are its compartments by colour,
so their figure is also the colour probe; pepper_swap's objects are the red and the green pepper by name.

    wayvla-vision-probe --checkpoint wayvla_core/wayvla_core/checkpoints/default --per-task 600

With ``--checkpoint``, nothing is trained: the checkpoint's own encoder, frozen, encodes every camera of the robot
at the reset pose, and a ridge read-out of its flattened tokens (its strength chosen by 5-fold cross-validation on
the training layouts alone) finds the objects' positions, per camera and from all cameras together: which view a
trained policy could read a scene from, and whether feeding it another camera would help.

    wayvla-vision-probe --checkpoint C --plan --task shelf_placement --per-task 400 --seed-start 60000

With ``--plan`` as well, the probed state is the planner's hidden state of the first plan block (the positions
that decide the first waypoints, which see the prefix alone: the fed cameras, the instruction, the state), at each
layout's reset as at run time; the read-outs are every object and goal, the task's targets as named, and each
arm's target (the scripted expert's choice, left first): whether the planner carries what its first plan needs,
on layouts it has not seen (on its own demos' seeds the same probe shows what it memorized).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np
import torch
from tqdm import tqdm

from wayvla_core.data.dataset import MAX_OBJECTS, object_labels
from wayvla_core.images import resize_area
from wayvla_core.models.configs import config_names, get_config
from wayvla_core.models.conv_vision import make_encoder
from wayvla_core.models.vision import preprocess_image

TASKS = ("pepper_banana", "pepper_swap", "shelf_placement")


def render(tasks: tuple[str, ...], per_task: int, seed_start: int) -> dict[str, dict]:
    """{task: {"images": [N, 224, 224, 3] uint8, "labels", "valid", "n_objects"}}."""
    from wayvla_sim.bagio import CAMERAS
    from wayvla_sim.layouts import render_layouts
    from wayvla_sim.sim import DualArmSim

    sim = DualArmSim(image_size=224, cameras=CAMERAS[:1])
    seeds = list(range(seed_start, seed_start + per_task))
    out = {}
    for t in tasks:
        images, objects = render_layouts(sim, t, seeds, 224, 90)
        lab = [object_labels(json.loads(o)) for o in objects]
        out[t] = {"images": images, "labels": np.stack([a for a, _ in lab]), "valid": np.stack([v for _, v in lab]),
                  "n_objects": len(sim.task.scene_objects())}
        if objects:
            assert len(json.loads(objects[0])["initial_positions_m"]) <= MAX_OBJECTS
    sim.close()
    return out


def render_cameras(task: str, seeds: list[int], size: int, jpeg_quality: int = 90) -> tuple[dict, np.ndarray,
                                                                                          np.ndarray]:
    """({camera: [N, size, size, 3] uint8}, labels [N, MAX_OBJECTS, 4], valid [N, MAX_OBJECTS, 2]) of every camera
    at the reset pose, JPEG and resized as the demos' images are."""
    from wayvla_core.data.dataset import decode_resize
    from wayvla_sim.bagio import CAMERAS
    from wayvla_sim.demos import scene_layout
    from wayvla_sim.sim import DualArmSim

    sim = DualArmSim(image_size=224, cameras=CAMERAS)
    images = {c: np.zeros((len(seeds), size, size, 3), np.uint8) for c in CAMERAS}
    labels, valid = [], []
    for i, seed in enumerate(tqdm(seeds, desc=f"{task} layouts", unit="layout")):
        sim.reset(task, seed)
        for c in CAMERAS:
            ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(sim.render(c)[..., ::-1]),
                                    [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                raise RuntimeError(f"JPEG encoding of {task} seed {seed} failed")
            images[c][i] = decode_resize(jpeg.tobytes(), (size, size))
        lab, val = object_labels(scene_layout(sim))
        labels.append(lab)
        valid.append(val)
    n_objects = len(sim.task.scene_objects())
    sim.close()
    return images, np.stack(labels)[:, :n_objects], np.stack(valid)[:, :n_objects]


def ridge_error(x: np.ndarray, y: np.ndarray, test: np.ndarray, lams=(1e0, 1e1, 1e2, 1e3, 1e4)) -> tuple[float,
                                                                                                             float]:
    """Held-out position RMS (cm) of a ridge read-out x -> y [N, K, 2] (m), its strength chosen by 5-fold
    cross-validation on the training rows; and the lambda chosen."""
    tr = np.flatnonzero(~test)
    mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6
    z = (x - mu) / sd
    flat = y.reshape(len(y), -1)

    def fit(rows: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:  # dual form: fewer layouts than features
        a, ym = z[rows], flat[rows].mean(0)
        w = a.T @ np.linalg.solve(a @ a.T + lam * np.eye(len(rows)), flat[rows] - ym)
        return w, ym

    def rms(rows: np.ndarray, w: np.ndarray, ym: np.ndarray) -> float:
        p = (z[rows] @ w + ym).reshape(len(rows), -1, 2)
        return float(np.sqrt(((p - y[rows]) ** 2).sum(-1).mean()) * 100)

    folds = np.arange(len(tr)) % 5
    cv = {lam: np.mean([rms(tr[folds == k], *fit(tr[folds != k], lam)) for k in range(5)]) for lam in lams}
    lam = min(cv, key=cv.get)
    return rms(np.flatnonzero(test), *fit(tr, lam)), lam


def probe_checkpoint(path: str, tasks: tuple[str, ...], per_task: int, seed_start: int, held: int = 5) -> dict:
    """{task: {"blind": cm, camera or "all": (cm, lambda)}}: a frozen-token ridge probe of each camera."""
    from wayvla_core.checkpoint import load_checkpoint

    model = load_checkpoint(path)
    enc, size = model.planner.vision, model.cfg.image_size
    out = {}
    seeds = list(range(seed_start, seed_start + per_task))
    for t in tasks:
        images, y, v = render_cameras(t, seeds, size)
        if not v[..., 0].all():
            raise ValueError(f"{t}: a layout lacks an object's position")
        y = y[..., :2]
        test = np.arange(per_task) % held == 0
        feats = {}
        with torch.inference_mode():
            for c, ims in images.items():
                x = torch.stack([preprocess_image(im, size) for im in ims])
                feats[c] = torch.cat([enc(x[i:i + 64]).flatten(1) for i in range(0, len(x), 64)]).float().numpy()
        feats["all"] = np.concatenate(list(feats.values()), 1)
        blind = float(np.sqrt(((y[test] - y[~test].mean(0)) ** 2).sum(-1).mean()) * 100)
        out[t] = {"blind": blind, "fed": list(model.cfg.cameras),
                  **{c: ridge_error(f, y, test) for c, f in feats.items()}}
    return out


PLAN_TARGETS = ("scene", "named", "arms")  # every object and goal; the task's targets; each arm's target


def plan_features(task: str, seeds: list[int], model) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The planner's hidden state of the first plan block (the positions that see the prefix alone: cameras,
    instruction, state, as at run time) at each layout's reset, flattened [N, L*W]; and per target set of
    ``PLAN_TARGETS`` the xy labels [N, K, 2] (m): ``scene_layout``'s, the targets in the task's order, and in the
    arms' order (left first: the scripted expert's choice, ``expert_objects``)."""
    from wayvla_core.types import Observation
    from wayvla_sim.demos import object_layout, scene_layout
    from wayvla_sim.rollout import expert_objects
    from wayvla_sim.sim import DualArmSim

    planner, cams = model.planner, tuple(model.cfg.cameras)
    sim = DualArmSim(image_size=224, cameras=cams)
    feats, labels = [], {k: [] for k in PLAN_TARGETS}
    for seed in tqdm(seeds, desc=f"{task} plan states", unit="layout"):
        instruction = sim.reset(task, seed)
        obs = Observation({c: sim.render(c) for c in cams}, sim.joint_positions(), instruction)
        with torch.inference_mode():
            x = planner.prepare([obs])
            blank = torch.zeros((1, planner.L), dtype=torch.long)
            h = planner.block_ar_hidden(x, blank, torch.zeros_like(blank, dtype=torch.bool))  # [1, L, W]
        feats.append(h.flatten().float().numpy())
        named = object_layout(sim)
        arms = dict(named, arm_objects=expert_objects(sim, task, model.profile))
        for k, objects, order in (("scene", scene_layout(sim), "task"), ("named", named, "task"),
                                  ("arms", arms, "arm")):
            lab, val = object_labels(objects, order=order)
            labels[k].append(lab[val[:, 0], :2])
    sim.close()
    return np.stack(feats), {k: np.stack(v) for k, v in labels.items()}


def probe_plan(path: str, tasks: tuple[str, ...], per_task: int, seed_start: int, held: int = 5) -> dict:
    """{task: {target: (cm, lambda, blind cm)}}: a ridge probe of the first plan block's hidden state for each
    target set of ``PLAN_TARGETS`` on held-out layouts."""
    from wayvla_core.checkpoint import load_checkpoint

    model = load_checkpoint(path).float()
    seeds = list(range(seed_start, seed_start + per_task))
    out = {}
    for t in tasks:
        x, ys = plan_features(t, seeds, model)
        test = np.arange(per_task) % held == 0
        out[t] = {}
        for k, y in ys.items():
            blind = float(np.sqrt(((y[test] - y[~test].mean(0)) ** 2).sum(-1).mean()) * 100)
            out[t][k] = (*ridge_error(x, y, test), blind)
    return out


def resize(images: np.ndarray, size: int) -> torch.Tensor:
    small = [resize_area(im, (size, size)) if im.shape[0] != size else im for im in images]
    return torch.stack([preprocess_image(im, size) for im in small])


def probe(config: str, data: dict[str, dict], steps: int, batch: int, seed: int, held: int = 5) -> dict:
    cfg = get_config(config)
    torch.manual_seed(seed)
    width = cfg.backbone.width
    enc = make_encoder(cfg.vision, width)
    head = torch.nn.Linear(cfg.vision.num_tokens * width, 4 * MAX_OBJECTS)
    x = torch.cat([resize(d["images"], cfg.image_size) for d in data.values()])
    y = torch.from_numpy(np.concatenate([d["labels"] for d in data.values()]))
    v = torch.from_numpy(np.concatenate([d["valid"] for d in data.values()]))
    task_of = np.concatenate([[t] * len(d["images"]) for t, d in data.items()])
    test = np.arange(len(x)) % held == 0
    tr = torch.from_numpy(np.flatnonzero(~test))
    opt = torch.optim.AdamW([*enc.parameters(), *head.parameters()], lr=1e-3, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(seed)

    def predict(images: torch.Tensor) -> torch.Tensor:
        return head(enc(images).flatten(1)).view(-1, MAX_OBJECTS, 4)

    t0 = time.perf_counter()
    for step in tqdm(range(steps), desc=f"probe {config}", unit="step"):
        lr = 1e-3 * min(1.0, (step + 1) / 20) * 0.5 * (1 + np.cos(np.pi * step / steps))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = tr[torch.randint(len(tr), (batch,), generator=gen)]
        p, lab, val = predict(x[idx]), y[idx], v[idx]
        pos = ((p[..., :2] - 10 * lab[..., :2]) ** 2).sum(-1)[val[..., 0]].mean()
        yaw = ((p[..., 2:] - lab[..., 2:]) ** 2).sum(-1)[val[..., 1]]
        loss = pos + (yaw.mean() if len(yaw) else 0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    train_s = time.perf_counter() - t0
    enc.eval()
    with torch.inference_mode():
        te = np.flatnonzero(test)
        pred = torch.cat([predict(x[te[i:i + 64]]) for i in range(0, len(te), 64)])
    out = {"config": config, "image_size": cfg.image_size, "tokens": cfg.vision.num_tokens,
           "train_s": round(train_s, 1), "tasks": {}}
    for t, d in data.items():
        rows_tr = np.flatnonzero(~test & (task_of == t))
        rows_te = np.flatnonzero(test & (task_of == t))
        k = np.searchsorted(te, rows_te)
        P, L, V = pred[k].numpy(), y[rows_te].numpy(), v[rows_te].numpy()
        mean = y[rows_tr].numpy().mean(0)  # the layout-blind guess
        res = {}
        for group, slots in (("objects", range(d["n_objects"])), ("goals", range(d["n_objects"], MAX_OBJECTS))):
            s = [i for i in slots if V[:, i, 0].any()]
            if not s:
                continue
            err = np.sqrt(((P[:, s, :2] / 10 - L[:, s, :2]) ** 2).sum(-1)[V[:, s, 0]].mean()) * 100
            blind = np.sqrt(((mean[s, :2] - L[:, s, :2]) ** 2).sum(-1)[V[:, s, 0]].mean()) * 100
            res[group] = (float(err), float(blind))
        yv = V[:, :, 1]
        if yv.any():
            e = ((P[..., 2:] - L[..., 2:]) ** 2).sum(-1)[yv].mean()
            b = ((mean[None, :, 2:] - L[..., 2:]) ** 2).sum(-1)[yv].mean()
            res["yaw"] = float(e / b)
        out["tasks"][t] = res
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wayvla-vision-probe", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", nargs="+", default=["small", "small_conv"], help="model configs whose encoders run")
    ap.add_argument("--task", nargs="+", default=list(TASKS), help="tasks whose layouts are rendered")
    ap.add_argument("--per-task", type=int, default=600, help="layouts per task (every fifth held out)")
    ap.add_argument("--seed-start", type=int, default=50000, help="first layout seed (outside demos and evaluation)")
    ap.add_argument("--steps", type=int, default=400, help="training steps of each encoder")
    ap.add_argument("--batch", type=int, default=32, help="layouts per step")
    ap.add_argument("--seed", type=int, default=0, help="seed of the weights and the batch order")
    ap.add_argument("--checkpoint", help="probe this checkpoint's frozen encoder on every camera instead (no training)")
    ap.add_argument("--plan", action="store_true",
                    help="with --checkpoint: probe the first plan block's hidden state (cameras, instruction and "
                         "state seen) for every object, the task's targets and each arm's target")
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)
    if a.plan and not a.checkpoint:
        print("wayvla-vision-probe: error: --plan probes a trained planner: it needs --checkpoint", file=sys.stderr)
        return 2
    if a.checkpoint:
        if a.per_task < 10:
            print("wayvla-vision-probe: error: --per-task >= 10 with --checkpoint", file=sys.stderr)
            return 2
        try:
            res = (probe_plan if a.plan else probe_checkpoint)(a.checkpoint, tuple(a.task), a.per_task, a.seed_start)
        except (OSError, ValueError) as e:
            print(f"wayvla-vision-probe: error: {a.checkpoint}: {e}", file=sys.stderr)
            return 2
        what = {"scene": "every object and goal", "named": "the targets as named", "arms": "each arm's target"}
        for t, r in res.items():
            for c, v in r.items():
                if a.plan:
                    print(f"{t} plan block, {what[c]}: {v[0]:.2f} cm (blind {v[2]:.2f}, ridge lambda {v[1]:g})")
                elif c not in ("blind", "fed"):
                    note = " fed to the model" if c in r["fed"] else ""
                    print(f"{t} {c} objects position error: {v[0]:.2f} cm (blind {r['blind']:.2f}, ridge "
                          f"lambda {v[1]:g}){note}")
        if a.json:
            with open(a.json, "w") as f:
                json.dump({"args": vars(a), "results": res}, f, indent=1)
        return 0
    bad = [c for c in a.config if c not in config_names() or c == "pi05"]
    if bad:
        print(f"wayvla-vision-probe: error: configs {bad}: one of {[c for c in config_names() if c != 'pi05']}",
              file=sys.stderr)
        return 2
    if a.per_task < 5 or a.steps < 1 or a.batch < 1:
        print("wayvla-vision-probe: error: --per-task >= 5, --steps and --batch >= 1", file=sys.stderr)
        return 2
    data = render(tuple(a.task), a.per_task, a.seed_start)
    results = [probe(c, data, a.steps, a.batch, a.seed) for c in a.config]
    for r in results:
        c = r["config"]
        print(f"{c} image_size: {r['image_size']} px")
        print(f"{c} tokens: {r['tokens']} per camera")
        print(f"{c} train time: {r['train_s']} s")
        for t, res in r["tasks"].items():
            for group in ("objects", "goals"):
                if group in res:
                    err, blind = res[group]
                    print(f"{c} {t} {group} position error: {err:.2f} cm (blind {blind:.2f})")
            if "yaw" in res:
                print(f"{c} {t} yaw error: {res['yaw']:.2f} (1 = blind)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "results": results}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
