"""`wayvla-train`: joint training of the planner and the action expert (paper §4.4).

    wayvla-train --config small --data data/demos --out ckpt/small [--decoder block_ar|token_ar]
                 [--conditioning suffix|naive|ngm] [--steps N] [--batch-planner 80 --batch-expert 80]
                 [--knowledge-insulation] [--lora-rank 16] [--seed 0] [--resume]
    torchrun --nproc_per_node 2 -m wayvla_core.train ...      (DDP; gloo on CPU, nccl on GPUs)

Every step takes a batch of planner windows and one of expert segments (global sizes, split over ranks) and
minimizes CE + λ·FM (λ = 1.7) with AdamW, linear warm-up then cosine decay, and gradient clipping. Held-out
episodes give a validation loss every --val-every steps. The output directory is a checkpoint
(model.safetensors + config.json, loadable by wayvla_core.policy) that is rewritten every --save-every steps,
plus train_state.pt (optimizer, schedule, step, RNG) for --resume, train_log.jsonl and losses.png.
LoRA (peft, rank 16 by default for the pi05 config) wraps every linear layer of the vision encoder, backbone and
expert; the new NGM route and the Block-AR query are trained in full. Saved weights are LoRA-merged.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from wayvla_core.checkpoint import default_metadata, load_checkpoint, load_into, save_checkpoint
from wayvla_core.models.configs import config_names, get_config, with_cameras
from wayvla_core.models.ngm import MODES
from wayvla_core.models.planner import DECODERS
from wayvla_core.models.vla import FM_WEIGHT, WayvlaModel, trainable_share
from wayvla_core.profiles import get_profile, profile_names

STATE = "train_state.pt"
FULLY_TRAINED = ("expert.ngm.", "expert.null_", "planner.first_query")  # new parts: no pretrained weights to adapt
# the localization read-outs' figures in the log: losses, and their yaw errors unweighted (0 exact, ~1 blind)
OBJECT_LOG = ("obj", "obj_vision", "obj_frames", "obj_yaw", "obj_vision_yaw", "obj_frames_yaw")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="wayvla-train", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small", choices=config_names())
    ap.add_argument("--profile", default="dual_arm", choices=profile_names())
    ap.add_argument("--data", required=True, type=Path, help="directory of demonstration episode bags")
    ap.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    ap.add_argument("--decoder", default="block_ar", choices=DECODERS)
    ap.add_argument("--conditioning", default=None, choices=MODES, help="default: the config's (ngm)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-planner", type=int, default=80, help="planner windows per step (global)")
    ap.add_argument("--batch-expert", type=int, default=80, help="expert segments per step (global)")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--min-lr-ratio", type=float, default=0.1, help="cosine decay ends at lr * this")
    ap.add_argument("--warmup", type=int, default=None, help="warm-up steps (default: 5%% of --steps)")
    ap.add_argument("--weight-decay", type=float, default=0.01)
    ap.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip")
    ap.add_argument("--fm-weight", type=float, default=FM_WEIGHT, help="λ of CE + λ·FM")
    ap.add_argument("--knowledge-insulation", action="store_true", help="no expert gradients into the backbone")
    ap.add_argument("--lora-rank", type=int, default=None, help="LoRA rank (default: 16 for pi05, 0 = full training)")
    ap.add_argument("--val-episodes", type=int, default=None, help="held-out episodes (default: ~10%%, at least 1)")
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--val-batches", type=int, default=4)
    ap.add_argument("--save-every", type=int, default=200)
    ap.add_argument("--cameras", nargs="+", default=None,
                    help="the cameras that feed the model, in order (default: the config's; the vision encoder is "
                         "shared by all, so --init weights load into another set too)")
    ap.add_argument("--init", type=Path, default=None, help="start from this wayvla checkpoint's weights")
    ap.add_argument("--init-stats", action="store_true",
                    help="keep the --init checkpoint's normalization (the planner's token bins, the expert's action "
                         "scaling, NGM's sigma) instead of recomputing it from --data: a fine-tune on data of "
                         "another spread (e.g. takeover demos) would otherwise shift every bin under the learned "
                         "weights")
    ap.add_argument("--init-pi05", type=Path, default=None,
                    help="start from an openpi / LeRobot pi0.5 PyTorch checkpoint (planner + expert; --config pi05)")
    ap.add_argument("--text-tokenizer", type=Path, default=None,
                    help="PaliGemma's SentencePiece model file (paligemma_tokenizer.model), needed by --config pi05")
    ap.add_argument("--fp16", action="store_true", help="store the checkpoint weights as float16")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true", help="continue from --out/train_state.pt")
    ap.add_argument("--stop-at", type=int, default=None,
                    help="end this run after this step of the --steps schedule, saved as an interrupted run "
                         "is (--resume continues it); default: run the whole schedule")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    ap.add_argument("--shift-prob", type=float, default=0.1, help="±1-step observation shift of planner windows")
    ap.add_argument("--state-noise-prob", type=float, default=0.0,
                    help="share of planner windows whose state block is perturbed (targets kept)")
    ap.add_argument("--state-noise-bins", type=int, default=0, help="largest per-joint offset of that noise, bins")
    ap.add_argument("--plan-noise-prob", type=float, default=0.0,
                    help="share of teacher-forced plan blocks whose values are perturbed as inputs (targets kept)")
    ap.add_argument("--plan-noise-bins", type=int, default=0, help="largest per-joint offset of that noise, bins")
    ap.add_argument("--object-weight", type=float, default=0.0,
                    help="weight of the auxiliary localization loss (target objects' xy from every plan position; "
                         "needs the episodes' objects.json, wayvla-sim-demos --annotate); 0 = off")
    ap.add_argument("--object-vision-weight", type=float, default=0.0,
                    help="weight of the localization loss on the vision encoder's tokens (the same objects' xy "
                         "from the first camera's image tokens, a training-only head; needs objects.json); 0 = off")
    ap.add_argument("--object-yaw-weight", type=float, default=0.0,
                    help="weight, within both localization losses, of the yaws that decide a grasp (cos/sin of n x "
                         "yaw, n the object's symmetry; needs objects.json with yaws, wayvla-sim-demos --annotate); "
                         "0 = positions only")
    ap.add_argument("--object-yaw-names", nargs="+", default=None, metavar="NAME",
                    help="the objects whose yaw the read-outs learn (default: every one with a yaw symmetry); "
                         "e.g. banana: the blocks' yaws are not readable at 56 px and share its read-out slot")
    ap.add_argument("--self-feed-prob", type=float, default=0.0,
                    help="share of planner windows whose teacher-forced blocks are the planner's own greedy decoding "
                         "of the same prefix (scheduled sampling; targets stay the demonstration's); 0 = off")
    ap.add_argument("--object-frames", type=int, default=0,
                    help="extra frames per step for the image-token read-out (--object-vision-weight): any step "
                         "before an episode's first grasp, the first camera only, one small ViT pass each; the "
                         "yaws need far more labelled images than a planner batch's pre-grasp windows; 0 = off")
    ap.add_argument("--object-frames-pool", type=Path, nargs="+", default=None, metavar="NPZ",
                    help="wayvla-sim-layouts files: half of --object-frames' frames (all of them when no demo has "
                         "a labelled pre-grasp step) come from these layouts, one frame each, instead of the demos' "
                         "few layouts; every 50th layout is held out and its read-out error logged "
                         "(val_obj_frames, in dm^2 (+ the yaw term); val_obj_frames_yaw)")
    ap.add_argument("--vision-only", action="store_true",
                    help="train the planner's vision encoder alone, on --object-frames' labelled frames through "
                         "the image-token read-out (a pre-training stage before a fine-tune from its output: a "
                         "from-scratch encoder has no pretrained features that carry the objects' positions and "
                         "yaws); every other weight is saved as --init has it")
    ap.add_argument("--freeze-vision", action="store_true",
                    help="keep the planner's vision encoder as --init has it (e.g. after a --vision-only stage: "
                         "the plan loss on a few thousand layouts would otherwise pull its features towards "
                         "recognizing those layouts)")
    ap.add_argument("--object-first-block", action="store_true",
                    help="the plan-position localization loss on the first plan block only (its positions see the "
                         "prefix, no teacher-forced waypoint that gives the objects away)")
    ap.add_argument("--first-window-frac", type=float, default=0.0,
                    help="share of each planner batch drawn from the episodes' first windows (the plan from the "
                         "start, the one that must come from the images)")
    a = ap.parse_args(argv)
    for name in ("steps", "batch_planner", "batch_expert", "val_every", "save_every"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    if not 0.0 <= a.state_noise_prob <= 1.0 or a.state_noise_bins < 0:
        ap.error("--state-noise-prob must be in [0, 1] and --state-noise-bins >= 0")
    if not 0.0 <= a.plan_noise_prob <= 1.0 or a.plan_noise_bins < 0:
        ap.error("--plan-noise-prob must be in [0, 1] and --plan-noise-bins >= 0")
    if a.object_weight < 0 or a.object_vision_weight < 0:
        ap.error("--object-weight and --object-vision-weight must be >= 0")
    if a.object_yaw_weight < 0 or (a.object_yaw_weight and not (a.object_weight or a.object_vision_weight)):
        ap.error("--object-yaw-weight must be >= 0 and is a part of the localization losses: it needs "
                 "--object-weight or --object-vision-weight > 0")
    if a.object_yaw_names and not a.object_yaw_weight:
        ap.error("--object-yaw-names picks the yaws of --object-yaw-weight: it needs --object-yaw-weight > 0")
    if a.object_frames < 0 or (a.object_frames and a.object_vision_weight == 0):
        ap.error("--object-frames must be >= 0 and feeds the image-token read-out: it needs --object-vision-weight > 0")
    if a.vision_only and not (a.object_frames and a.object_vision_weight and a.init):
        ap.error("--vision-only trains the encoder on --object-frames' frames (the image-token read-out, "
                 "--object-vision-weight > 0) and keeps the rest of --init: it needs all three")
    if a.freeze_vision and (a.vision_only or not a.init or a.object_vision_weight or a.object_frames):
        ap.error("--freeze-vision keeps --init's encoder (needs --init) and contradicts --vision-only, "
                 "--object-vision-weight and --object-frames (they train the encoder)")
    if a.object_frames_pool and not a.object_frames:
        ap.error("--object-frames-pool is where --object-frames' frames come from: it needs --object-frames > 0")
    for f in a.object_frames_pool or ():
        if not f.is_file():
            ap.error(f"--object-frames-pool {f} does not exist (write it with wayvla-sim-layouts)")
    if a.object_first_block and a.object_weight == 0:
        ap.error("--object-first-block moves the plan-position localization loss: it needs --object-weight > 0")
    if not 0.0 <= a.self_feed_prob <= 1.0:
        ap.error("--self-feed-prob must be in [0, 1]")
    if not 0.0 <= a.first_window_frac <= 1.0:
        ap.error("--first-window-frac must be in [0, 1]")
    if a.stop_at is not None and not 1 <= a.stop_at <= a.steps:
        ap.error(f"--stop-at {a.stop_at} must be a step of the schedule, 1..--steps ({a.steps})")
    if a.lora_rank is not None and a.lora_rank < 0:
        ap.error("--lora-rank must be >= 0")
    if not a.data.is_dir():
        ap.error(f"--data {a.data} is not a directory of episode bags")
    return a


# --- distributed ----------------------------------------------------------------------------------------------
def setup_distributed(device_arg: str) -> tuple[int, int, torch.device]:
    """(rank, world, device). torchrun sets RANK / WORLD_SIZE / LOCAL_RANK; a plain run is rank 0 of 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if device_arg == "auto":
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(device_arg)
        if device.type == "cuda" and device.index is None:
            device = torch.device(f"cuda:{local}")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world, device


# --- LoRA ---------------------------------------------------------------------------------------------------
def apply_lora(model: WayvlaModel, rank: int) -> nn.Module:
    """LoRA on every linear layer (vision, backbone, expert) through peft, in place; new parts train in full."""
    from peft import LoraConfig, inject_adapter_in_model

    targets = [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and not n.startswith(FULLY_TRAINED)]
    inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=rank, lora_dropout=0.0, target_modules=targets), model)
    for n, p in model.named_parameters():
        p.requires_grad = "lora_" in n or n.startswith(FULLY_TRAINED)
    return model


def merged_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The plain model's state dict: LoRA deltas merged into their base weights, peft's key names undone."""
    from peft.tuners.lora import LoraLayer

    deltas = {}
    for name, mod in model.named_modules():
        if isinstance(mod, LoraLayer) and mod.active_adapters:
            deltas[f"{name}.weight"] = sum(mod.get_delta_weight(a) for a in mod.active_adapters)
    out = {}
    for k, v in model.state_dict().items():
        if "lora_" in k:
            continue
        k2 = k.replace(".base_layer.", ".")
        out[k2] = (v + deltas[k2].to(v.dtype)) if k2 in deltas else v
    return out


def init_from_pi05(model: WayvlaModel, path: Path) -> str:
    """Planner (PaliGemma) and action expert weights from an openpi / LeRobot pi0.5 PyTorch checkpoint."""
    from wayvla_core.models.expert import load_openpi_expert
    from wayvla_core.models.weights import expert_tensors, load_planner_weights

    report = load_planner_weights(model.planner, path)
    fresh = load_openpi_expert(model.expert, expert_tensors(path))
    return (f"pi0.5 weights from {path} ({report.layout} layout, {report.loaded} planner tensors); expert parts "
            f"new to this work keep their init: {', '.join(sorted({k.split('.')[0] for k in fresh}))}")


# --- data ----------------------------------------------------------------------------------------------------
def kept_normalization(init: Path | None):
    """(NormStats, sigma_delta) of the --init checkpoint, for --init-stats."""
    from wayvla_core.checkpoint import read_config
    from wayvla_core.tokenizer import NormStats

    if init is None:
        raise ValueError("--init-stats keeps the --init checkpoint's normalization: pass --init CHECKPOINT")
    cfg = read_config(init)
    return NormStats.from_dict(cfg["norm_stats"]), np.asarray(cfg["sigma_delta"], dtype=np.float64)


class Data:
    """Planner and expert datasets over the training episodes, and their held-out counterparts."""

    def __init__(self, args: argparse.Namespace, cfg, show: bool, stats=None, sigma: np.ndarray | None = None):
        """``stats`` / ``sigma``: normalization to keep (``--init-stats``); None = computed from the training
        episodes."""
        from torch.utils.data import Subset

        from wayvla_core.data.dataset import DemoDataset, norm_stats_from_episodes
        from wayvla_core.data.windows import expert_segments, sigma_delta
        from wayvla_core.tokenizer import WaypointTokenizer

        kw = dict(profile=args.profile, image_size=cfg.image_size, cameras=cfg.cameras,
                  vocab_size=cfg.backbone.vocab_size, seed=args.seed, progress=show)
        yaw_names = tuple(args.object_yaw_names) if args.object_yaw_names else None
        self.planner = DemoDataset(args.data, kind="planner", shift_prob=args.shift_prob, object_yaw_names=yaw_names,
                                   state_noise_prob=args.state_noise_prob, state_noise_bins=args.state_noise_bins,
                                   plan_noise_prob=args.plan_noise_prob, plan_noise_bins=args.plan_noise_bins, **kw)
        if tuple(self.planner.camera_names) != tuple(cfg.cameras):
            raise ValueError(f"episodes under {args.data} carry cameras {self.planner.camera_names}; "
                             f"config {cfg.name!r} needs {cfg.cameras}")
        eps = self.planner.episodes
        n = len(eps)
        n_val = args.val_episodes if args.val_episodes is not None else (max(1, round(0.1 * n)) if n >= 2 else 0)
        if n_val >= n:
            raise ValueError(f"--val-episodes {n_val} leaves no training episode (the data has {n})")
        order = np.random.default_rng(args.seed).permutation(n)
        self.val_eps = sorted(int(k) for k in order[:n_val])
        train_eps = [k for k in range(n) if k not in self.val_eps]
        p = self.planner.profile
        self.norm_stats = norm_stats_from_episodes([eps[k].episode for k in train_eps]) if stats is None else stats
        tok = WaypointTokenizer(p, self.norm_stats, vocab_size=cfg.backbone.vocab_size)
        self.planner.tokenizer = tok
        self.expert = DemoDataset(args.data, kind="expert", tokenizer=tok, **{**kw, "progress": False})
        segs = [s for k in train_eps for s in expert_segments(eps[k].episode, p, self.planner.frames[k])]
        self.sigma_delta = sigma_delta(segs, self.norm_stats, p.n_config) if sigma is None else sigma

        def split(ds, keep):
            return Subset(ds, [i for i, (k, _) in enumerate(ds.index) if (k in self.val_eps) == keep])

        self.train = {"planner": split(self.planner, False), "expert": split(self.expert, False)}
        # positions in train["planner"] of the episodes' first windows (i = 0: the plan from the start)
        self.first_windows = [j for j, i in enumerate(self.train["planner"].indices) if self.planner.index[i][1] == 0]
        self.val = {"planner": split(self.planner, True), "expert": split(self.expert, True)}
        self.episode_names = [e.episode.name for e in eps]
        # (episode, step) of every training step before the first grasp, where the objects are where objects.json
        # says: the pool of --object-frames
        self.label_frames = [(k, s) for k in train_eps if self.planner.object_labels[k][1].any()
                             for s in range(self.planner.first_grasp[k])]

        self.pool, self.pool_val = None, None
        if getattr(args, "object_frames_pool", None):
            self.pool, self.pool_val = load_frames_pool(args.object_frames_pool, cfg.image_size, yaw_names)

    def object_frames(self, n: int, seed: int, step: int, rank: int) -> dict:
        """``n`` labelled frames for ``step`` (seeded per step and rank: a resumed run draws the same): from the
        demos' pre-grasp steps, half of them from the layout pool when there is one."""
        import torch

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


POOL_VAL_EVERY = 50  # every 50th layout of a pool is held out (spread over its tasks)


def load_frames_pool(paths: list[Path], image_size: int, yaw_names: tuple[str, ...] | None
                     ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``wayvla-sim-layouts`` files as (training, held-out) frame sets of {"images", "objects", "objects_valid"}."""
    from wayvla_core.data.dataset import object_labels
    from wayvla_core.data.layouts import load_layouts

    images, objects, valid = [], [], []
    for path in paths:
        f = load_layouts(path)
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


def planner_batch(data: Data, args: argparse.Namespace, step: int, rank: int, world: int) -> list[int]:
    """This rank's planner windows of ``step``: the epoch permutation, with ``--first-window-frac`` of them
    replaced by first windows drawn with a seeded generator (the same on a resumed run)."""
    idx = batch_indices(len(data.train["planner"]), args.batch_planner, step, args.seed, rank, world)
    n_first = round(args.first_window_frac * len(idx))
    if n_first and data.first_windows:
        rng = np.random.default_rng((args.seed, step, rank, 11))
        idx[:n_first] = rng.choice(data.first_windows, size=n_first).tolist()
    return idx


def collate_subset(ds, idx: list[int]) -> dict:
    from wayvla_core.data.dataset import collate

    return collate([ds[i] for i in idx])


# --- schedule ------------------------------------------------------------------------------------------------
def lr_lambda(warmup: int, total: int, min_ratio: float):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        prog = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * prog))

    return f


@torch.no_grad()
def validate(model: WayvlaModel, data: Data, args: argparse.Namespace) -> dict[str, float] | None:
    if len(data.val["planner"]) == 0 or len(data.val["expert"]) == 0:
        return None
    was = model.training
    model.eval()
    gen = torch.Generator(device=model.device).manual_seed(1234)  # the same t and ε at every validation
    ce, fm = [], []
    for kind, losses, bs in (("planner", ce, args.batch_planner), ("expert", fm, args.batch_expert)):
        ds = data.val[kind]
        for b in range(args.val_batches):
            idx = list(range(b * bs, min(len(ds), (b + 1) * bs)))
            if not idx:
                break
            batch = collate_subset(ds, idx)
            losses.append(model.planner_loss(batch, args.decoder).item() if kind == "planner"
                          else model.expert_loss(batch, gen).item())
    out = {}
    if data.pool_val is not None and model.object_head is not None:  # the read-out on layouts it never trains on
        with torch.no_grad():
            pool, read_out, yaws = data.pool_val, [], []
            for b in range(0, len(pool["images"]), 256):
                model.object_log = {}
                read_out.append(model.object_frames_loss({k: torch.from_numpy(v[b:b + 256]) for k, v in pool.items()}))
                yaws += [model.object_log["obj_frames_yaw"]] if "obj_frames_yaw" in model.object_log else []
            out["val_obj_frames"] = float(torch.stack(read_out).mean())
            if yaws:
                out["val_obj_frames_yaw"] = float(torch.stack(yaws).mean())
    model.train(was)
    c, f = float(np.mean(ce)), float(np.mean(fm))
    return {"val_ce": c, "val_fm": f, "val_loss": c + model.fm_weight * f, **out}


def plot_losses(log: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ("ce", "fm") if any("ce" in r for r in log) else ("obj_frames", "obj_frames_yaw")  # --vision-only
    titles = {"ce": "planner cross-entropy", "fm": "flow-matching loss", "obj_frames": "image read-out loss",
              "obj_frames_yaw": "image read-out yaw error"}
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for i, key in enumerate(keys):
        t = [r for r in log if key in r]
        ax[i].plot([r["step"] for r in t], [r[key] for r in t], label="train", lw=0.8)
        v = [r for r in log if f"val_{key}" in r]
        if v:
            ax[i].plot([r["step"] for r in v], [r[f"val_{key}"] for r in v], "o-", label="validation")
        ax[i].set_title(titles[key])
        ax[i].set_xlabel("step")
        ax[i].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def check_in_sync(model: nn.Module, world: int) -> None:
    """DDP keeps replicas identical; verify it (a silent divergence would make rank 0's checkpoint a lie)."""
    with torch.no_grad():
        s = torch.stack([p.double().sum() for p in model.parameters()]).sum().reshape(1)
    sums = [torch.zeros_like(s) for _ in range(world)]
    dist.all_gather(sums, s)
    vals = [float(x) for x in sums]
    if max(vals) - min(vals) > 1e-6 * (1 + abs(vals[0])):
        raise RuntimeError(f"DDP replicas diverged: parameter checksums {vals}")
    if dist.get_rank() == 0:
        print(f"wayvla-train: {world} replicas in sync (parameter checksum {vals[0]:.6f})", flush=True)


# --- main ----------------------------------------------------------------------------------------------------
def train(args: argparse.Namespace) -> Path:
    rank, world, device = setup_distributed(args.device)
    main_proc = rank == 0
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    cfg = get_config(args.config, args.profile)
    if args.cameras:
        known = get_profile(args.profile).camera_names
        unknown = [c for c in args.cameras if c not in known]
        if unknown or len(set(args.cameras)) != len(args.cameras):
            raise ValueError(f"--cameras {' '.join(args.cameras)}: each once, of the {args.profile} robot's "
                             f"{', '.join(known)}")
        cfg = with_cameras(cfg, tuple(args.cameras))
    if args.conditioning:
        cfg = replace(cfg, conditioning=args.conditioning)
    if world > 1 and not main_proc:
        dist.barrier()  # rank 0 builds the episode cache first; concurrent builds of one cache entry collide
    kept = kept_normalization(args.init) if args.init_stats else (None, None)
    data = Data(args, cfg, show=main_proc, stats=kept[0], sigma=kept[1])
    if world > 1 and main_proc:
        dist.barrier()
    text = None
    if args.text_tokenizer is not None:
        from wayvla_core.models.text import SentencePieceTokenizer

        text = SentencePieceTokenizer(args.text_tokenizer, cfg.max_text_len)
        text.model_file = str(args.text_tokenizer.resolve())  # recorded in config.json so the checkpoint reloads it
    model = WayvlaModel(cfg, data.norm_stats, data.sigma_delta, text_tokenizer=text, fm_weight=args.fm_weight,
                        knowledge_insulation=args.knowledge_insulation)
    if args.init_pi05 is not None:
        msg = init_from_pi05(model, args.init_pi05)
        if main_proc:
            print(f"wayvla-train: {msg}", flush=True)
    if args.init is not None:
        init = load_checkpoint(args.init)
        load_into(model, init.state_dict(), source=str(args.init), may_lack=("expert.ngm.", "expert.null_"))
        model.set_sigma_delta(data.sigma_delta)
    if args.object_weight > 0 or args.object_vision_weight > 0:
        from wayvla_core.data.dataset import MAX_OBJECTS

        if not any(v.any() for _, v in data.planner.object_labels):
            raise ValueError(f"--object-weight / --object-vision-weight: no episode under {args.data} has an "
                             f"objects.json; write them with `wayvla-sim-demos --annotate --out {args.data}`")
        if args.object_frames and not data.label_frames:
            raise ValueError(f"--object-frames: no training episode under {args.data} has a labelled step before "
                             "its first grasp")
        if args.object_yaw_weight and not any(v[:, 1].any() for _, v in data.planner.object_labels):
            raise ValueError(f"--object-yaw-weight: no episode under {args.data} has an object yaw that counts "
                             f"(objects.json without yaws, or no object named {args.object_yaw_names}?); "
                             f"rewrite them with "
                             f"`wayvla-sim-demos --annotate --out {args.data}`")
        model.add_object_head(MAX_OBJECTS, args.object_weight, args.object_vision_weight, args.object_first_block,
                              args.object_yaw_weight)
    model.self_feed_prob = args.self_feed_prob
    if args.vision_only:
        if world > 1:
            raise ValueError("--vision-only runs in one process (a few minutes on a CPU); start it without torchrun")
        for name, p in model.named_parameters():
            p.requires_grad = name.startswith(("planner.vision.", "object_head.vision."))
    if args.freeze_vision:
        for p in model.planner.vision.parameters():
            p.requires_grad = False
    lora = args.lora_rank if args.lora_rank is not None else (16 if args.config == "pi05" else 0)
    if lora:
        apply_lora(model, lora)
    model.to(device).train()
    torch.manual_seed(args.seed + 1000 * rank)  # same initial weights everywhere, different t and ε per rank
    n_train, n_total = trainable_share(model)
    if main_proc:
        print(f"wayvla-train: {args.config}/{args.profile}, {cfg.conditioning} conditioning, {args.decoder}, "
              f"{f'LoRA rank {lora}' if lora else 'full training'}; trainable {n_train:,} of {n_total:,} "
              f"parameters ({100 * n_train / n_total:.2f}%); {world} process(es) on {device}; "
              f"{len(data.train['planner'])} planner windows / {len(data.train['expert'])} expert segments "
              f"for training, {len(data.val_eps)} held-out episode(s)", flush=True)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, betas=(0.9, 0.95), weight_decay=args.weight_decay)
    warmup = args.warmup if args.warmup is not None else max(1, args.steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(warmup, args.steps, args.min_lr_ratio))
    start, log = 0, []
    state_file = args.out / STATE
    if args.resume:
        if not state_file.is_file():
            raise FileNotFoundError(f"--resume: {state_file} does not exist (no interrupted run in {args.out})")
        st = torch.load(state_file, map_location=device, weights_only=False)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        start, log = st["step"], st["log"]
        torch.set_rng_state(st["rng"][rank] if rank < len(st["rng"]) else st["rng"][0])
        if main_proc:
            print(f"wayvla-train: resumed at step {start} from {state_file}", flush=True)
    net = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                                  find_unused_parameters=args.decoder == "token_ar")
    meta = default_metadata(data=str(args.data.resolve()), data_seed=args.seed, config=args.config,
                            decoder=args.decoder, conditioning=cfg.conditioning, lora_rank=lora,
                            episodes=data.episode_names, val_episodes=[data.episode_names[k] for k in data.val_eps],
                            world_size=world, trainable_params=n_train, total_params=n_total)

    def save(step: int) -> None:
        rng = [torch.get_rng_state()]
        if world > 1:
            rng = [None] * world
            dist.all_gather_object(rng, torch.get_rng_state())
        if not main_proc:
            return
        args.out.mkdir(parents=True, exist_ok=True)
        last = next((r for r in reversed(log) if "loss" in r), {})
        val = next((r for r in reversed(log) if "val_loss" in r), {})
        save_checkpoint(args.out, model, fp16=args.fp16, state_dict=merged_state_dict(model) if lora else None,
                        metadata={**meta, "step": step, "train": last, "validation": val})
        tmp = args.out / (STATE + ".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "step": step, "log": log, "rng": rng, "args": vars(args) | {"data": str(args.data),
                                                                               "out": str(args.out)}}, tmp)
        tmp.replace(state_file)
        (args.out / "train_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
        plot_losses(log, args.out / "losses.png")

    end = args.steps if args.stop_at is None else args.stop_at
    bar = tqdm(range(start, end), initial=start, total=args.steps, disable=not main_proc, desc="train")
    t0 = time.perf_counter()
    for step in bar:
        data.planner.set_epoch(step)  # reseeds the ±1 observation shifts
        frames = (data.object_frames(max(1, args.object_frames // world), args.seed, step, rank)
                  if args.object_frames else None)
        if args.vision_only:  # the image-token read-out alone: no planner or expert batch
            model.object_log = {}
            f = model.object_frames_loss(frames)
            out = {"loss": model.object_vision_weight * f, "obj_frames": f.detach(), **model.object_log}
        else:
            bp = collate_subset(data.train["planner"], planner_batch(data, args, step, rank, world))
            if frames is not None:
                bp["object_frames"] = frames
            be = collate_subset(data.train["expert"], batch_indices(len(data.train["expert"]), args.batch_expert,
                                                                    step, args.seed + 1, rank, world))
            out = net(bp, be, args.decoder)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, args.clip)
        opt.step()
        sched.step()
        rec = {"step": step + 1, "loss": out["loss"].item(), **{k: out[k].item() for k in ("ce", "fm") if k in out},
               "lr": sched.get_last_lr()[0], "grad_norm": float(gnorm), "time_s": time.perf_counter() - t0}
        rec |= {k: out[k].item() for k in OBJECT_LOG if k in out}
        if world > 1:  # report the mean over ranks
            t = torch.tensor([rec["loss"], rec["ce"], rec["fm"]], device=device)
            dist.all_reduce(t)
            rec["loss"], rec["ce"], rec["fm"] = (t / world).tolist()
        log.append(rec)
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            v = validate(model, data, args)
            if v:
                log.append({"step": step + 1, **v})
                if main_proc:
                    tqdm.write(f"step {step + 1}: " + " ".join(f"{k} {x:.4f}" for k, x in v.items()
                                                                if k != "val_loss"))
        bar.set_postfix(**{k: f"{rec[k]:.3f}" for k in ("ce", "fm") if k in rec}, lr=f"{rec['lr']:.1e}",
                        **{k: f"{rec[k]:.3f}" for k in OBJECT_LOG if k in rec})
        if (step + 1) % args.save_every == 0 or step + 1 == end:
            save(step + 1)
    if start >= end and main_proc:
        print(f"wayvla-train: {args.out} already holds step {start} of {args.steps}; nothing to do", flush=True)
    if world > 1:
        check_in_sync(model, world)
        dist.barrier()  # no rank may tear gloo down while another still talks to it (aborts at exit)
        dist.destroy_process_group()
    if main_proc:
        print(f"wayvla-train: wrote {args.out}", flush=True)
    return args.out


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        train(args)
    except (FileNotFoundError, ValueError) as e:
        print(f"wayvla-train: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"wayvla-train: interrupted; continue with --resume (last save in {args.out})", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
