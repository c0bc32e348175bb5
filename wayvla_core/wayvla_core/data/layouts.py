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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez(tmp, images=np.asarray(images, np.uint8), tasks=np.array(list(tasks)),
             seeds=np.asarray(list(seeds), np.int64), objects=np.array(list(objects)))
    tmp.replace(path)


def load_layouts(path: Path | str) -> dict[str, np.ndarray]:
    """A ``wayvla-sim-layouts`` file, checked: ``images``, ``tasks``, ``seeds``, ``objects`` of one length."""
    try:
        with np.load(path) as f:
            out = {k: f[k] for k in KEYS}
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path} is not a wayvla-sim-layouts file (images, tasks, seeds, objects): {e}") from None
    n = len(out["images"])
    if out["images"].ndim != 4 or out["images"].dtype != np.uint8 or out["images"].shape[-1] != 3 or n == 0:
        raise ValueError(f"{path}: images must be [N > 0, H, W, 3] uint8, got {out['images'].shape} "
                         f"{out['images'].dtype}")
    if any(len(v) != n for v in out.values()):
        raise ValueError(f"{path}: images, tasks, seeds and objects differ in length "
                         f"({', '.join(f'{k} {len(v)}' for k, v in out.items())})")
    return out


