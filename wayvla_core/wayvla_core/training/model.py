"""The model a run trains: its config, the weights it starts from (a wayvla checkpoint, a pi0.5 checkpoint), the
training-only read-out heads, which parameters train (vision only, frozen vision, LoRA), and the LoRA merge that
saves plain weights.

LoRA (peft, rank 16 by default for the pi05 config) wraps every linear layer of the vision encoder, backbone and
expert; the new NGM route and the Block-AR query are trained in full. Saved weights are LoRA-merged.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from wayvla_core.checkpoint import load_checkpoint, load_into
from wayvla_core.models.configs import get_config, with_cameras
from wayvla_core.models.vla import WayvlaModel
from wayvla_core.training.config import TrainConfig

FULLY_TRAINED = ("expert.ngm.", "expert.null_", "planner.first_query")  # new parts: no pretrained weights to adapt


def model_config(cfg: TrainConfig):
    """The WayvlaConfig of the run: the named config with the run's cameras and conditioning."""
    m = cfg.model
    mcfg = get_config(m.config, m.profile)
    if m.cameras:
        mcfg = with_cameras(mcfg, tuple(m.cameras))
    if m.conditioning:
        mcfg = replace(mcfg, conditioning=m.conditioning)
    return mcfg


def kept_normalization(init: Path):
    """(NormStats, sigma_delta) of the init checkpoint, for ``init.keep_stats``."""
    from wayvla_core.checkpoint import read_config
    from wayvla_core.tokenizer import NormStats

    c = read_config(init)
    return NormStats.from_dict(c["norm_stats"]), np.asarray(c["sigma_delta"], dtype=np.float64)


def build_model(cfg: TrainConfig, mcfg, data, world: int = 1, log=print) -> WayvlaModel:
    """The model on the CPU: initialized as ``cfg.init`` says, with the read-out heads, the trainable parts set,
    LoRA applied."""
    from wayvla_core.data.dataset import MAX_OBJECTS

    text = None
    if cfg.model.text_tokenizer is not None:
        from wayvla_core.models.text import SentencePieceTokenizer

        text = SentencePieceTokenizer(cfg.model.text_tokenizer, mcfg.max_text_len)
        text.model_file = str(Path(cfg.model.text_tokenizer).resolve())  # in config.json: the checkpoint reloads it
    model = WayvlaModel(mcfg, data.norm_stats, data.sigma_delta, text_tokenizer=text, fm_weight=cfg.model.fm_weight,
                        knowledge_insulation=cfg.trainable.knowledge_insulation)
    if cfg.init.pi05 is not None:
        log(f"wayvla-train: {init_from_pi05(model, cfg.init.pi05)}")
    if cfg.init.checkpoint is not None:
        init = load_checkpoint(cfg.init.checkpoint)
        load_into(model, init.state_dict(), source=str(cfg.init.checkpoint), may_lack=("expert.ngm.", "expert.null_"))
        model.set_sigma_delta(data.sigma_delta)
    r = cfg.readouts
    if r.any:
        data.check_labels(cfg)
        model.add_object_head(MAX_OBJECTS, r.object_weight, r.object_vision_weight, r.object_first_block,
                              r.object_yaw_weight)
    if cfg.trainable.vision_only:
        if world > 1:
            raise ValueError("--vision-only runs in one process (a few minutes on a CPU); start it without torchrun")
        for name, p in model.named_parameters():
            p.requires_grad = name.startswith(("planner.vision.", "object_head.vision."))
    if cfg.trainable.freeze_vision:
        for p in model.planner.vision.parameters():
            p.requires_grad = False
    if cfg.lora_rank:
        apply_lora(model, cfg.lora_rank)
    return model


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
