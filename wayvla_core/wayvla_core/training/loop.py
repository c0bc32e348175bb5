"""The training loop of one ``TrainConfig``: processes (DDP: gloo on CPU, nccl on GPUs), the learning-rate
schedule, the steps, validation, and saving / resuming.

Every step takes a batch of planner windows and one of expert segments (global sizes, split over ranks) and
minimizes the joint objective with AdamW, linear warm-up then cosine decay, and gradient clipping. Held-out
episodes give a validation loss every ``schedule.val_every`` steps. The output directory is a checkpoint
(model.safetensors + config.json, loadable by wayvla_core.policy) rewritten every ``schedule.save_every`` steps,
plus train_state.pt (optimizer, schedule, step, RNG) to resume from, train_log.jsonl and losses.png.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from wayvla_core.checkpoint import default_metadata, save_checkpoint
from wayvla_core.models.vla import trainable_share
from wayvla_core.training import data as data_mod
from wayvla_core.training.config import TRAIN_STATE, TrainConfig
from wayvla_core.training.model import (
    build_model,
    kept_normalization,
    lora_rank,
    merged_state_dict,
    model_config,
    pi05_start,
)
from wayvla_core.training.objectives import OBJECT_LOG, joint_loss, validation, vision_only_loss
from wayvla_core.training.plots import plot_losses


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


def lr_lambda(warmup: int, total: int, min_ratio: float):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        prog = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * prog))

    return f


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


def reached_step(out: Path) -> int:
    """The step of the checkpoint in ``out`` (0 if there is none)."""
    try:
        return int(json.loads((Path(out) / "config.json").read_text()).get("metadata", {}).get("step", 0))
    except (OSError, ValueError):
        return 0


def train(cfg: TrainConfig, provenance: dict | None = None) -> Path:
    """Run ``cfg`` (``cfg.check_paths()`` first); ``provenance``: metadata written into every save (a recipe stage's,
    from the stage objects). Returns the checkpoint directory."""
    cfg.check_paths()
    out, sch, opt_cfg = Path(cfg.out), cfg.schedule, cfg.optim
    rank, world, device = setup_distributed(cfg.device)
    main_proc = rank == 0
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    pi05 = pi05_start(cfg)  # None unless init.pi05: then the config its shapes spell
    mcfg = model_config(cfg, pi05)
    if world > 1 and not main_proc:
        dist.barrier()  # rank 0 builds the episode cache first; concurrent builds of one cache entry collide
    kept = (None, None)
    if cfg.init.keep_stats:  # the --init checkpoint's normalization, else the pi0.5 directory's (sigma from the data)
        kept = kept_normalization(cfg.init.checkpoint) if cfg.init.checkpoint is not None else (pi05.stats, None)
    data = data_mod.Data(cfg, mcfg, show=main_proc, stats=kept[0], sigma=kept[1])
    if world > 1 and main_proc:
        dist.barrier()
    model = build_model(cfg, mcfg, data, world, log=lambda m: print(m, flush=True) if main_proc else None,
                        start=pi05)
    model.to(device).train()
    torch.manual_seed(cfg.seed + 1000 * rank)  # same initial weights everywhere, different t and ε per rank
    n_train, n_total = trainable_share(model)
    lora = lora_rank(cfg, mcfg)
    if main_proc:
        print(f"wayvla-train: {mcfg.name}/{cfg.model.profile}, {mcfg.conditioning} conditioning, "
              f"{cfg.model.decoder}, {f'LoRA rank {lora}' if lora else 'full training'}; trainable {n_train:,} of "
              f"{n_total:,} parameters ({100 * n_train / n_total:.2f}%); {world} process(es) on {device}; "
              f"{len(data.train['planner'])} planner windows"
              f"{f' ({len(data.reset_plans)} of them reset plans)' if data.reset_plans else ''} / "
              f"{len(data.train['expert'])} expert segments "
              f"for training, {len(data.val_eps)} held-out episode(s)", flush=True)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=opt_cfg.lr, betas=(0.9, 0.95), weight_decay=opt_cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg.warmup, sch.steps, opt_cfg.min_lr_ratio))
    start, log = 0, []
    state_file = out / TRAIN_STATE
    if cfg.resume:
        if not state_file.is_file():
            raise FileNotFoundError(f"--resume: {state_file} does not exist (no interrupted run in {out})")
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
                                                  find_unused_parameters=cfg.model.decoder == "token_ar")
    root = Path(cfg.data.root).resolve()
    ruled = cfg.data.demos or cfg.data.takeovers or cfg.plan_files()
    meta = default_metadata(data=f"{root}: {cfg.data.describe()}" if ruled else str(root),
                            data_seed=cfg.seed, config=mcfg.name, decoder=cfg.model.decoder,
                            conditioning=mcfg.conditioning, lora_rank=lora, episodes=data.episode_names,
                            val_episodes=[data.episode_names[k] for k in data.val_eps], world_size=world,
                            trainable_params=n_train, total_params=n_total, train_config=cfg.to_dict(),
                            **(provenance or {}))
    if pi05 is not None:
        meta["init_pi05"] = {"checkpoint": str(pi05.directory.path.resolve()), "kind": pi05.directory.kind,
                             "layout": pi05.layout, "asset_id": cfg.init.pi05_source()[1],
                             "stats_kept": bool(cfg.init.keep_stats and cfg.init.checkpoint is None)}

    def save(step: int) -> None:
        rng = [torch.get_rng_state()]
        if world > 1:
            rng = [None] * world
            dist.all_gather_object(rng, torch.get_rng_state())
        if not main_proc:
            return
        out.mkdir(parents=True, exist_ok=True)
        last = next((r for r in reversed(log) if "loss" in r), {})
        val = next((r for r in reversed(log) if "val_loss" in r), {})
        save_checkpoint(out, model, fp16=cfg.fp16, state_dict=merged_state_dict(model) if lora else None,
                        metadata={**meta, "step": step, "train": last, "validation": val})
        tmp = out / (TRAIN_STATE + ".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "step": step, "log": log, "rng": rng, "config": cfg.to_dict()}, tmp)
        tmp.replace(state_file)
        (out / "train_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
        plot_losses(log, out / "losses.png")

    end = sch.end
    r = cfg.readouts
    bar = tqdm(range(start, end), initial=start, total=sch.steps, disable=not main_proc, desc="train")
    t0 = time.perf_counter()
    for step in bar:
        data.planner.set_epoch(step)  # reseeds the ±1 observation shifts
        frames = (data.object_frames(max(1, r.object_frames // world), cfg.seed, step, rank)
                  if r.object_frames else None)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            if cfg.trainable.vision_only:  # the image-token read-out alone: no planner or expert batch
                loss, metrics = vision_only_loss(model, frames)
            else:
                bp = data_mod.collate_subset(data.train["planner"],
                                             data_mod.planner_batch(data, cfg, step, rank, world))
                if frames is not None:
                    bp["object_frames"] = frames
                be = data_mod.collate_subset(data.train["expert"], data_mod.expert_batch(data, cfg, step, rank, world))
                loss, metrics = joint_loss(net, bp, be, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, opt_cfg.clip)
        opt.step()
        sched.step()
        rec = {"step": step + 1, "loss": loss.item(), **{k: metrics[k] for k in ("ce", "fm") if k in metrics},
               "lr": sched.get_last_lr()[0], "grad_norm": float(gnorm), "time_s": time.perf_counter() - t0}
        rec |= {k: metrics[k] for k in OBJECT_LOG if k in metrics}
        if world > 1:  # report the mean over ranks
            t = torch.tensor([rec["loss"], rec["ce"], rec["fm"]], device=device)
            dist.all_reduce(t)
            rec["loss"], rec["ce"], rec["fm"] = (t / world).tolist()
        log.append(rec)
        if (step + 1) % sch.val_every == 0 or step + 1 == sch.steps:
            v = validation(model, data, cfg)
            if v:
                log.append({"step": step + 1, **v})
                if main_proc:
                    tqdm.write(f"step {step + 1}: " + " ".join(f"{k} {x:.4f}" for k, x in v.items()
                                                                if k != "val_loss"))
        bar.set_postfix(**{k: f"{rec[k]:.3f}" for k in ("ce", "fm") if k in rec}, lr=f"{rec['lr']:.1e}",
                        **{k: f"{rec[k]:.3f}" for k in OBJECT_LOG if k in rec})
        if (step + 1) % sch.save_every == 0 or step + 1 == end:
            save(step + 1)
    if start >= end and main_proc:
        print(f"wayvla-train: {out} already holds step {start} of {sch.steps}; nothing to do", flush=True)
    if world > 1:
        check_in_sync(model, world)
        dist.barrier()  # no rank may tear gloo down while another still talks to it (aborts at exit)
        dist.destroy_process_group()
    if main_proc:
        print(f"wayvla-train: wrote {out}", flush=True)
    return out
