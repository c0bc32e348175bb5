"""The file of ``wayvla-sim-layouts``: labelled single frames of many scene layouts (``wayvla-train
--object-frames-pool``). One ``.npz``: ``images`` [N, H, W, 3] uint8 (the first camera), ``tasks`` [N] str,
``seeds`` [N] int64 and ``objects`` [N] str (each the JSON of that layout's ``objects.json``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

KEYS = ("images", "tasks", "seeds", "objects")


def save_layouts(path: Path, images: np.ndarray, tasks: Sequence[str], seeds: Sequence[int],
                 objects: Sequence[str]) -> None:
    """Write the file whole, then rename it into place: an interrupted run leaves no half file at ``path``."""
    _write_whole(path, images=np.asarray(images, np.uint8), tasks=np.array(list(tasks)),
                 seeds=np.asarray(list(seeds), np.int64), objects=np.array(list(objects)))


def _write_whole(path: Path, **arrays: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _read(path: Path | str, keys: tuple[str, ...], what: str) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as f:
            return {k: f[k] for k in keys}
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path} is not a {what} file ({', '.join(keys)}): {e}; write it with {what}") from None


def load_layouts(path: Path | str) -> dict[str, np.ndarray]:
    """A ``wayvla-sim-layouts`` file, checked: ``images``, ``tasks``, ``seeds``, ``objects`` of one length."""
    out = _read(path, KEYS, "wayvla-sim-layouts")
    n = len(out["images"])
    if out["images"].ndim != 4 or out["images"].dtype != np.uint8 or out["images"].shape[-1] != 3 or n == 0:
        raise ValueError(f"{path}: images must be [N > 0, H, W, 3] uint8, got {out['images'].shape} "
                         f"{out['images'].dtype}")
    if any(len(v) != n for v in out.values()):
        raise ValueError(f"{path}: images, tasks, seeds and objects differ in length "
                         f"({', '.join(f'{k} {len(v)}' for k, v in out.items())})")
    return out


# ``wayvla-sim-layouts --plans``: each layout also a first planner window (the scripted expert's plan from the reset)
PLAN_KEYS = KEYS + ("cameras", "plan_images", "instructions", "states", "plan_q", "plan_gripper", "plan_duration",
                    "plan_waypoints")


def save_plans(path: Path, **arrays: np.ndarray) -> None:
    """The ``--plans`` file: ``PLAN_KEYS``, written whole and renamed into place."""
    missing = [k for k in PLAN_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"save_plans: missing {missing}")
    _write_whole(path, **{k: np.asarray(arrays[k]) for k in PLAN_KEYS})


def load_plans(path: Path | str) -> dict[str, np.ndarray]:
    """A ``wayvla-sim-layouts --plans`` file, checked: every key of ``PLAN_KEYS``, one length."""
    out = _read(path, PLAN_KEYS, "`wayvla-sim-layouts --plans`")
    n = len(out["images"])
    per_layout = [k for k in PLAN_KEYS if k != "cameras"]
    if n == 0 or any(len(out[k]) != n for k in per_layout):
        raise ValueError(f"{path}: the layouts' arrays differ in length or are empty "
                         f"({', '.join(f'{k} {len(out[k])}' for k in per_layout)})")
    im = out["plan_images"]
    if im.ndim != 5 or im.dtype != np.uint8 or im.shape[1] != len(out["cameras"]) or im.shape[-1] != 3:
        raise ValueError(f"{path}: plan_images must be [N, {len(out['cameras'])} cameras, H, W, 3] uint8, got "
                         f"{im.shape} {im.dtype}")
    return out
