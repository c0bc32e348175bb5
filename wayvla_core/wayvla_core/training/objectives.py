"""The losses a step minimizes and validation measures, each returning ``(loss, metrics)``.

The joint objective (paper §4.4) is CE(planner windows) + λ·FM(expert segments) (λ = ``model.fm_weight``, 1.7),
plus the weighted localization read-outs where the config has them (``WayvlaModel.add_object_head``); it runs
through the (possibly DDP-wrapped) module's forward, so DDP sees every parameter that takes part. Metrics are
floats: the parts of the loss, detached, and the read-outs' unweighted yaw errors.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from wayvla_core.models.vla import WayvlaModel
from wayvla_core.training.config import TrainConfig
from wayvla_core.training.data import Data, collate_subset

# the localization read-outs' figures in the log: losses, and their yaw errors unweighted (0 exact, ~1 blind)
OBJECT_LOG = ("obj", "obj_vision", "obj_frames", "obj_yaw", "obj_vision_yaw", "obj_frames_yaw")


def _floats(metrics: dict[str, torch.Tensor]) -> dict[str, float]:
    return {k: float(v) for k, v in metrics.items()}


def joint_loss(net: nn.Module, planner_batch: dict, expert_batch: dict, cfg: TrainConfig
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """CE + λ·FM (+ the read-outs) of one step's batches; ``net`` is the model or its DDP wrapper."""
    out = net(planner_batch, expert_batch, cfg.model.decoder, self_feed_prob=cfg.augment.self_feed_prob)
    loss = out.pop("loss")
    return loss, _floats(out)


def vision_only_loss(model: WayvlaModel, frames: dict) -> tuple[torch.Tensor, dict[str, float]]:
    """The image-token read-out alone on labelled frames (``trainable.vision_only``: no planner or expert batch)."""
    f, metrics = model.object_frames_loss(frames)
    return model.object_vision_weight * f, {"obj_frames": float(f), **_floats(metrics)}


@torch.no_grad()
def validation(model: WayvlaModel, data: Data, cfg: TrainConfig) -> dict[str, float] | None:
    """Teacher-forced CE and FM on the held-out episodes (the same t and ε every time), and the image read-out on
    the held-out layouts of the pool; None without held-out episodes."""
    if len(data.val["planner"]) == 0 or len(data.val["expert"]) == 0:
        return None
    was = model.training
    model.eval()
    gen = torch.Generator(device=model.device).manual_seed(1234)  # the same t and ε at every validation
    ce, fm = [], []
    for kind, losses, bs in (("planner", ce, cfg.optim.batch_planner), ("expert", fm, cfg.optim.batch_expert)):
        ds = data.val[kind]
        for b in range(cfg.schedule.val_batches):
            idx = list(range(b * bs, min(len(ds), (b + 1) * bs)))
            if not idx:
                break
            batch = collate_subset(ds, idx)
            losses.append(model.planner_loss(batch, cfg.model.decoder).item() if kind == "planner"
                          else model.expert_loss(batch, gen).item())
    out = {}
    if data.pool_val is not None and model.object_head is not None:  # the read-out on layouts it never trains on
        pool, read_out, yaws = data.pool_val, [], []
        for b in range(0, len(pool["images"]), 256):
            loss, metrics = model.object_frames_loss({k: torch.from_numpy(v[b:b + 256]) for k, v in pool.items()})
            read_out.append(float(loss))
            yaws += [float(metrics["obj_frames_yaw"])] if "obj_frames_yaw" in metrics else []
        out["val_obj_frames"] = float(np.mean(read_out))
        if yaws:
            out["val_obj_frames_yaw"] = float(np.mean(yaws))
    model.train(was)
    c, f = float(np.mean(ce)), float(np.mean(fm))
    return {"val_ce": c, "val_fm": f, "val_loss": c + model.fm_weight * f, **out}
