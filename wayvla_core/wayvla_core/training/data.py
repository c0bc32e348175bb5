"""What a training step reads: the planner and expert datasets over the training episodes and their held-out
counterparts, the labelled-frame pool of the image read-out, and the seeded batches (a resumed run draws exactly
the batches it would have drawn)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from wayvla_core.training.config import TrainConfig

POOL_VAL_EVERY = 50  # every 50th layout of a pool is held out (spread over its tasks)


def held_out(n: int, seed: int, n_val: int | None = None) -> list[int]:
    """Indices (into the episodes sorted by name) of the held-out episodes: ``n_val`` (default ~10 %, at least 1
    where there are 2) drawn by a permutation seeded with the run's seed."""
    n_val = n_val if n_val is not None else (max(1, round(0.1 * n)) if n >= 2 else 0)
    if n_val >= n:
        raise ValueError(f"--val-episodes {n_val} leaves no training episode (the data has {n})")
    return sorted(int(k) for k in np.random.default_rng(seed).permutation(n)[:n_val])


class Data:
    """Planner and expert datasets over the training episodes, and their held-out counterparts."""

    def __init__(self, cfg: TrainConfig, model_cfg, show: bool, stats=None, sigma: np.ndarray | None = None):
        """``stats`` / ``sigma``: normalization to keep (``init.keep_stats``); None = computed from the training
        episodes."""
        from torch.utils.data import Subset

        from wayvla_core.data.dataset import DemoDataset, norm_stats_from_episodes
        from wayvla_core.data.windows import expert_segments, sigma_delta
        from wayvla_core.tokenizer import WaypointTokenizer

        d, aug = cfg.data, cfg.augment
        kw = dict(profile=cfg.model.profile, image_size=model_cfg.image_size, cameras=model_cfg.cameras,
                  vocab_size=model_cfg.backbone.vocab_size, seed=cfg.seed, progress=show, episodes=d.episode_dirs())
        yaw_names = cfg.readouts.object_yaw_names or None
        self.planner = DemoDataset(d.root, kind="planner", shift_prob=aug.shift_prob, object_yaw_names=yaw_names,
                                   object_order=cfg.readouts.object_order,
                                   state_noise_prob=aug.state_noise_prob, state_noise_bins=aug.state_noise_bins,
                                   plan_noise_prob=aug.plan_noise_prob, plan_noise_bins=aug.plan_noise_bins, **kw)
        if tuple(self.planner.camera_names) != tuple(model_cfg.cameras):
            raise ValueError(f"episodes under {d.root} carry cameras {self.planner.camera_names}; "
                             f"config {model_cfg.name!r} needs {model_cfg.cameras}")
        eps = self.planner.episodes
        self.val_eps = held_out(len(eps), cfg.seed, d.val_episodes)
        train_eps = [k for k in range(len(eps)) if k not in self.val_eps]
        p = self.planner.profile
        self.norm_stats = norm_stats_from_episodes([eps[k].episode for k in train_eps]) if stats is None else stats
        tok = WaypointTokenizer(p, self.norm_stats, vocab_size=model_cfg.backbone.vocab_size)
        self.planner.tokenizer = tok
        self.expert = DemoDataset(d.root, kind="expert", tokenizer=tok, **{**kw, "progress": False})
        segs = [s for k in train_eps for s in expert_segments(eps[k].episode, p, self.planner.frames[k])]
        self.sigma_delta = sigma_delta(segs, self.norm_stats, p.n_config) if sigma is None else sigma

        def split(ds, keep):
            return Subset(ds, [i for i, (k, _) in enumerate(ds.index) if (k in self.val_eps) == keep])

        self.train = {"planner": split(self.planner, False), "expert": split(self.expert, False)}
        # positions in train["planner"] of the episodes' first windows (i = 0: the plan from the start)
        self.first_windows = [j for j, i in enumerate(self.train["planner"].indices) if self.planner.index[i][1] == 0]
        # the reset-plans files' layouts: more first windows, after the demos' (drawn as theirs are)
        self.reset_plans, plan_files = None, cfg.plan_files()
        if plan_files:
            from torch.utils.data import ConcatDataset

            from wayvla_core.data.dataset import ResetPlans

            self.reset_plans = ResetPlans(plan_files, self.planner, yaw_names, cfg.readouts.object_order)
            n = len(self.train["planner"])
            self.train["planner"] = ConcatDataset([self.train["planner"], self.reset_plans])
            self.first_windows += range(n, n + len(self.reset_plans))
        self.val = {"planner": split(self.planner, True), "expert": split(self.expert, True)}
        self.episode_names = [e.episode.name for e in eps]
        # (episode, step) of every training step before the first grasp, where the objects are where objects.json
        # says: the pool of the read-out's extra frames
        self.label_frames = [(k, s) for k in train_eps if self.planner.object_labels[k][1].any()
                             for s in range(self.planner.first_grasp[k])]
        self.pool, self.pool_val = None, None
        if cfg.pool_files():
            self.pool, self.pool_val = load_frames_pool(cfg.pool_files(), model_cfg.image_size, yaw_names)

    def check_labels(self, cfg: TrainConfig) -> None:
        """The read-outs need objects.json (and yaws where they learn yaws): a clear error where they are missing."""
        r, root = cfg.readouts, cfg.data.root
        if not r.any:
            return
        labels = self.planner.object_labels
        if not any(v.any() for _, v in labels):
            raise ValueError(f"--object-weight / --object-vision-weight: no episode under {root} has an "
                             f"objects.json; write them with `wayvla-sim-demos --annotate --out {root}`")
        if r.object_frames and not self.label_frames:
            raise ValueError(f"--object-frames: no training episode under {root} has a labelled step before its "
                             "first grasp")
        if r.object_yaw_weight and not any(v[:, 1].any() for _, v in labels):
            raise ValueError(f"--object-yaw-weight: no episode under {root} has an object yaw that counts "
                             f"(objects.json without yaws, or no object named {r.object_yaw_names}?); rewrite them "
                             f"with `wayvla-sim-demos --annotate --out {root}`")

    def object_frames(self, n: int, seed: int, step: int, rank: int) -> dict:
        """``n`` labelled frames for ``step`` (seeded per step and rank: a resumed run draws the same): from the
        demos' pre-grasp steps, half of them from the layout pool when there is one."""
        rng = np.random.default_rng((seed, 7, step, rank))
        n_pool = 0 if self.pool is None else (n if not self.label_frames else n - n // 2)
        pick = rng.integers(0, len(self.label_frames), n - n_pool) if n > n_pool else np.zeros(0, np.int64)
        ks = [self.label_frames[j] for j in pick]
        eps, labels = self.planner.episodes, self.planner.object_labels
        images = [eps[k].images_at(s)[0] for k, s in ks]
        objects, valid = [labels[k][0] for k, _ in ks], [labels[k][1] for k, _ in ks]
        if n_pool:
            j = rng.integers(0, len(self.pool["images"]), n_pool)
            images += list(self.pool["images"][j])
            objects += list(self.pool["objects"][j])
            valid += list(self.pool["objects_valid"][j])
        return {"images": torch.from_numpy(np.stack(images)), "objects": torch.from_numpy(np.stack(objects)),
                "objects_valid": torch.from_numpy(np.stack(valid))}


def load_frames_pool(paths, image_size: int, yaw_names: tuple[str, ...] | None
                     ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``wayvla-sim-layouts`` files as (training, held-out) frame sets of {"images", "objects", "objects_valid"}."""
    from wayvla_core.data.dataset import object_labels
    from wayvla_core.data.layouts import load_layouts

    images, objects, valid = [], [], []
    for path in paths:
        f = load_layouts(Path(path))
        if f["images"].shape[1:3] != (image_size, image_size):
            raise ValueError(f"--object-frames-pool {path} holds {f['images'].shape[1]} px frames; the config's "
                             f"images are {image_size} px: write it again with wayvla-sim-layouts --size {image_size}")
        for k, o in enumerate(f["objects"]):
            try:
                lab, v = object_labels(json.loads(str(o)), yaw_names)
            except ValueError as e:
                raise ValueError(f"--object-frames-pool {path}, layout {k} ({f['tasks'][k]} seed {f['seeds'][k]}): "
                                 f"{e}") from None
            objects.append(lab)
            valid.append(v)
        images.append(f["images"])
    pool = {"images": np.concatenate(images), "objects": np.stack(objects), "objects_valid": np.stack(valid)}
    held = np.arange(len(pool["images"])) % POOL_VAL_EVERY == 0
    return {k: v[~held] for k, v in pool.items()}, {k: v[held] for k, v in pool.items()}


def batch_indices(n: int, batch: int, step: int, seed: int, rank: int, world: int) -> list[int]:
    """This rank's share of the global batch of ``step``: epochs of seeded permutations, so a resumed run
    draws exactly the batches it would have drawn."""
    per_rank = max(1, batch // world)
    start = step * per_rank * world
    out = []
    while len(out) < per_rank:
        epoch, off = divmod(start + rank * per_rank + len(out), n)
        perm = np.random.default_rng((seed, epoch)).permutation(n)
        take = min(per_rank - len(out), n - off)
        out += perm[off : off + take].tolist()
    return out


def planner_batch(data: Data, cfg: TrainConfig, step: int, rank: int, world: int) -> list[int]:
    """This rank's planner windows of ``step``: the epoch permutation, with ``augment.first_window_frac`` of them
    replaced by first windows drawn with a seeded generator (the same on a resumed run)."""
    idx = batch_indices(len(data.train["planner"]), cfg.optim.batch_planner, step, cfg.seed, rank, world)
    n_first = round(cfg.augment.first_window_frac * len(idx))
    if n_first and data.first_windows:
        rng = np.random.default_rng((cfg.seed, step, rank, 11))
        idx[:n_first] = rng.choice(data.first_windows, size=n_first).tolist()
    return idx


def expert_batch(data: Data, cfg: TrainConfig, step: int, rank: int, world: int) -> list[int]:
    return batch_indices(len(data.train["expert"]), cfg.optim.batch_expert, step, cfg.seed + 1, rank, world)


def collate_subset(ds, idx: list[int]) -> dict:
    from wayvla_core.data.dataset import collate

    return collate([ds[i] for i in idx])
