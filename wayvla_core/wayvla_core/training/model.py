"""The model a run trains: its config, the weights it starts from (a wayvla checkpoint, a pi0.5 checkpoint), the
training-only read-out heads, which parameters train (vision only, frozen vision, LoRA), and the LoRA merge that
saves plain weights.

From a pi0.5 directory (``init.pi05``) the config is the one its weights' shapes spell (``checkpoint.prepare_pi05``:
``pi05`` for the real size, ``pi05-reduced`` for the test fixtures), with the run's cameras and conditioning; its
weights load through ``checkpoint.load_pi05_weights`` (the report's lines are logged).

LoRA (peft, rank 16 by default for a pi0.5 config) wraps every linear layer of the vision encoder, backbone and
expert; the new NGM route and the Block-AR query are trained in full. Saved weights are LoRA-merged.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from wayvla_core.checkpoint import Pi05Start, load_checkpoint, load_into, load_pi05_weights, prepare_pi05
from wayvla_core.models.configs import WayvlaConfig, get_config, with_cameras
from wayvla_core.models.vla import WayvlaModel
from wayvla_core.training.config import TRAIN_STATE, ConfigError, TrainConfig

NGM_KEYS = ("expert.ngm.", "expert.null_")  # the NGM route and its null goal: a suffix expert has neither
FULLY_TRAINED = (*NGM_KEYS, "planner.first_query")  # new parts: no pretrained weights to adapt


def pi05_start(cfg: TrainConfig) -> Pi05Start | None:
    """What ``init.pi05`` gives the run before its weights (config, statistics, tokenizer, notes), or None. The
    directory's statistics are required only where they are kept (``init.keep_stats`` without ``--init``)."""
    from wayvla_core.checkpoint import OPENPI, pi05_asset_ids, read_pi05_directory
    from wayvla_core.models.text import SentencePieceTokenizer

    src = cfg.init.pi05_source()
    if src is None:
        return None
    path, asset = src
    m = cfg.model
    d = read_pi05_directory(path)
    if d.kind == OPENPI and asset is None and len(ids := pi05_asset_ids(path)) > 1:
        raise ConfigError(f"--init-pi05 {path} holds statistics of several robots ({', '.join(ids)}); name this "
                          f"robot's with --init-pi05-asset ASSET_ID (e.g. --init-pi05-asset {ids[0]}): they check the "
                          "action padding, and --init-stats keeps them")
    text = SentencePieceTokenizer(m.text_tokenizer, d.max_text_len) if m.text_tokenizer is not None else None
    return prepare_pi05(path, m.profile, asset, text, tuple(m.cameras) if m.cameras else None,
                        m.conditioning or "ngm", require_stats=cfg.init.keep_stats and cfg.init.checkpoint is None)


def lora_rank(cfg: TrainConfig, mcfg: WayvlaConfig) -> int:
    """``--lora-rank``, else 16 for a pi0.5 model (the paper's LoRA) and 0 (full training) otherwise."""
    t = cfg.trainable.lora_rank
    return t if t is not None else (16 if mcfg.name.startswith("pi05") else 0)


def model_config(cfg: TrainConfig, start: Pi05Start | None = None) -> WayvlaConfig:
    """The WayvlaConfig of the run: the pi0.5 directory's (``start``, already with the run's cameras and
    conditioning), else the named config with the run's cameras and conditioning."""
    if start is not None:
        return start.config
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


def build_model(cfg: TrainConfig, mcfg: WayvlaConfig, data, world: int = 1, log=print,
                start: Pi05Start | None = None) -> WayvlaModel:
    """The model on the CPU: initialized as ``cfg.init`` says (``start``: the prepared ``init.pi05``, read here
    where not given), with the read-out heads, the trainable parts set, LoRA applied."""
    from wayvla_core.data.dataset import MAX_OBJECTS

    if start is None and cfg.init.pi05 is not None:
        start = pi05_start(cfg)
    text = None
    if start is not None:
        text = start.text_tokenizer
    elif cfg.model.text_tokenizer is not None:
        from wayvla_core.models.text import SentencePieceTokenizer

        text = SentencePieceTokenizer(cfg.model.text_tokenizer, mcfg.max_text_len)
        text.model_file = str(Path(cfg.model.text_tokenizer).resolve())  # in config.json: the checkpoint reloads it
    model = WayvlaModel(mcfg, data.norm_stats, data.sigma_delta, text_tokenizer=text, fm_weight=cfg.model.fm_weight,
                        knowledge_insulation=cfg.trainable.knowledge_insulation)
    if start is not None:
        for line in start.notes + load_pi05_weights(model, start):
            log(f"wayvla-train: {line}")
    if cfg.init.checkpoint is not None:
        weights = load_checkpoint(cfg.init.checkpoint).state_dict()
        if cfg.init.encoder_only:
            enc = {k[len("planner.vision."):]: v for k, v in weights.items() if k.startswith("planner.vision.")}
            load_into(model.planner.vision, enc, source=f"{cfg.init.checkpoint}'s vision encoder")
        else:
            if cfg.init.drop_ngm:
                if mcfg.conditioning != "suffix":
                    raise ConfigError(f"--init-drop-ngm: this run's conditioning is {mcfg.conditioning!r}, which has "
                                      "an NGM route to load; it is for --conditioning suffix")
                weights = {k: v for k, v in weights.items() if not k.startswith(NGM_KEYS)}
            load_into(model, weights, source=str(cfg.init.checkpoint), may_lack=NGM_KEYS)
            model.set_sigma_delta(data.sigma_delta)
    r = cfg.readouts
    if r.any:
        data.check_labels(cfg)
        model.add_object_head(MAX_OBJECTS, r.object_weight, r.object_vision_weight, r.object_first_block,
                              r.object_yaw_weight)
        if r.heads_from_init:
            log(f"wayvla-train: {load_object_heads(model, cfg)}")
    if cfg.trainable.vision_only:
        if world > 1:
            raise ValueError("--vision-only runs in one process (a few minutes on a CPU); start it without torchrun")
        for name, p in model.named_parameters():
            p.requires_grad = name.startswith(("planner.vision.", "object_head.vision."))
    if cfg.trainable.freeze_vision:
        for p in model.planner.vision.parameters():
            p.requires_grad = False
    rank = lora_rank(cfg, mcfg)
    if rank:
        apply_lora(model, rank)
    return model


def load_object_heads(model: WayvlaModel, cfg: TrainConfig) -> str:
    """The read-out heads of ``cfg.init.checkpoint``'s run (its train_state.pt) into ``model``'s new ones, where
    that run read out the same objects in the same order; -> a line for the log."""
    state_file = Path(cfg.init.checkpoint) / TRAIN_STATE
    st = torch.load(state_file, map_location="cpu", weights_only=False)  # this project's own file: config, log
    heads = {k[len("object_head."):]: v for k, v in st["model"].items() if k.startswith("object_head.")}
    if not heads:
        raise ConfigError(f"--object-heads-from-init: {state_file} holds no read-out heads (its run had none); "
                          "leave the flag off for new heads")
    theirs = {"object_order": "task", "object_yaw_names": None, "object_first_block": False,
              **st.get("config", {}).get("readouts", {})}
    ours = cfg.to_dict()["readouts"] | {"object_order": cfg.readouts.object_order}
    differ = [k for k in ("object_order", "object_yaw_names", "object_first_block")
              if (theirs[k] or None) != (ours[k] or None)]
    if differ:
        raise ConfigError(f"--object-heads-from-init: {state_file}'s run read out other targets ("
                          + ", ".join(f"{k} {theirs[k]!r}, this run {ours[k]!r}" for k in differ)
                          + "): its heads would start this run's read-out wrong; leave the flag off")
    load_into(model.object_head, heads, source=f"{state_file}'s read-out heads")
    return f"read-out heads from {state_file} (step {st.get('step', '?')})"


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
    """Planner (PaliGemma) and action expert weights from a safetensors file in openpi's / LeRobot's key names into
    a model of the same shapes (no action padding; a real pi0.5 directory goes through ``pi05_start`` and
    ``checkpoint.load_pi05_weights``)."""
    from wayvla_core.models.expert import load_openpi_expert
    from wayvla_core.models.weights import expert_tensors, load_planner_weights

    report = load_planner_weights(model.planner, path)
    fresh = load_openpi_expert(model.expert, expert_tensors(path))
    return (f"pi0.5 weights from {path} ({report.layout} layout, {report.loaded} planner tensors); expert parts "
            f"new to this work keep their init: {', '.join(sorted({k.split('.')[0] for k in fresh}))}")
