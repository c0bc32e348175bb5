"""Checkpoint directories: ``model.safetensors`` (weights, fp32 or fp16) + ``config.json`` (everything else).

config.json holds the model config, the robot profile, the action normalization statistics, σ_Δ, the tokenizer
settings, the training switches and metadata (command, data seed, git revision, time). A checkpoint is a local
path; nothing is downloaded. Loading checks every key and shape and says which one is wrong.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from wayvla_core.models.configs import VisionConfig, WayvlaConfig
from wayvla_core.models.gemma import GemmaConfig
from wayvla_core.tokenizer import NormStats

WEIGHTS, CONFIG = "model.safetensors", "config.json"
FORMAT, VERSION = "wayvla-checkpoint", 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as it is (corrupted, incomplete, or for another model)."""


def config_to_dict(cfg: WayvlaConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(d: dict) -> WayvlaConfig:
    d = dict(d)
    try:
        d["vision"] = VisionConfig(**d["vision"])
        d["backbone"] = GemmaConfig(**d["backbone"])
        d["expert"] = GemmaConfig(**d["expert"])
        d["cameras"] = tuple(d["cameras"])
        return WayvlaConfig(**d)
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"config.json has an invalid 'model' section: {e}") from None


def git_revision(cwd: Path | None = None) -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=cwd or Path(__file__).parent)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def default_metadata(**extra: Any) -> dict:
    return {"command": " ".join(sys.argv), "git_revision": git_revision(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **extra}


def save_checkpoint(path: Path | str, model, fp16: bool = False, metadata: dict | None = None,
                    state_dict: dict[str, torch.Tensor] | None = None) -> Path:
    """Write ``model`` (a WayvlaModel) to the directory ``path`` (created; existing files are replaced).

    ``state_dict`` overrides the weights (e.g. LoRA-merged weights of a peft-wrapped model).
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    sd = state_dict if state_dict is not None else model.state_dict()
    sd = {k: v for k, v in sd.items() if not k.startswith("object_head.")}  # a training-only head
    dtype = torch.float16 if fp16 else None
    tensors = {k: (v.detach().to("cpu", dtype) if dtype and v.is_floating_point() else v.detach().cpu()).contiguous()
               for k, v in sd.items()}
    tmp = path / (WEIGHTS + ".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(path / WEIGHTS)  # a crash never leaves a half-written model.safetensors behind
    text = model.planner.text_tokenizer
    cfg = {
        "format": FORMAT,
        "version": VERSION,
        "model": config_to_dict(model.cfg),
        "profile": model.cfg.profile,
        "norm_stats": model.norm_stats.to_dict(),
        "sigma_delta": model.sigma_delta.tolist(),
        "tokenizer": {"waypoint": {"vocab_size": model.planner.tok.vocab_size, "n_bins": model.planner.tok.n_bins},
                      "text": {"kind": type(text).__name__, "max_len": getattr(text, "max_len", None),
                               "model_file": getattr(text, "model_file", None)}},
        "training": {"fm_weight": model.fm_weight, "knowledge_insulation": model.knowledge_insulation},
        "dtype": "float16" if fp16 else "float32",
        "metadata": metadata if metadata is not None else default_metadata(),
    }
    (path / CONFIG).write_text(json.dumps(cfg, indent=1))
    return path


def read_config(path: Path | str) -> dict:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint directory {path} does not exist; pass the directory wayvla-train wrote")
    if not path.is_dir():
        raise CheckpointError(f"{path} is a file; a checkpoint is a directory holding {WEIGHTS} and {CONFIG}")
    for name in (CONFIG, WEIGHTS):
        if not (path / name).is_file():
            raise FileNotFoundError(f"checkpoint {path} lacks {name} (a checkpoint holds {WEIGHTS} and {CONFIG})")
    try:
        cfg = json.loads((path / CONFIG).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path / CONFIG} is corrupted (not valid JSON: {e})") from None
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
        raise CheckpointError(f"{path / CONFIG} is not a wayvla checkpoint config (format != {FORMAT!r})")
    for key in ("model", "norm_stats", "sigma_delta"):
        if key not in cfg:
            raise CheckpointError(f"{path / CONFIG} lacks the {key!r} entry")
    return cfg


def check_weights_file(f: Path) -> None:
    """Raise CheckpointError if `f` is shorter than its safetensors header says (a truncated copy or download) or
    has no safetensors header at all; the message gives both sizes."""
    size = f.stat().st_size
    with open(f, "rb") as fh:
        head = fh.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else -1
        if n < 2 or n > size - 8:
            why = "too short for a safetensors header" if n < 0 else f"its first 8 bytes announce a {n}-byte header"
            raise CheckpointError(f"{f} is corrupted: {size} bytes, {why} (truncated, or not a safetensors file); "
                                  "re-save or re-copy it")
        try:
            header = json.loads(fh.read(n))
            end = max((int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"), default=0)
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError, KeyError, TypeError, IndexError,
                ValueError) as e:
            raise CheckpointError(f"{f} is corrupted: not a safetensors file (its header does not parse: {e}); "
                                  "re-save or re-copy it") from None
    if size < 8 + n + end:
        raise CheckpointError(f"{f} is corrupted: truncated to {size} bytes, its header describes {8 + n + end}; "
                              "re-save or re-copy it")


def read_weights(path: Path | str) -> dict[str, torch.Tensor]:
    f = Path(path) / WEIGHTS
    check_weights_file(f)
    try:
        return load_file(str(f))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{f} is corrupted or not a safetensors file ({e}); re-save or re-copy it") from None


def load_into(model: torch.nn.Module, weights: dict[str, torch.Tensor], source: str = "checkpoint",
              may_lack: tuple[str, ...] = ()) -> None:
    """Strict load with errors that name the key (and both shapes). Keys starting with ``may_lack`` may be absent
    from ``weights`` (they keep the model's values, e.g. a new zero-initialized NGM route on a suffix checkpoint)."""
    own = model.state_dict()
    missing = sorted(k for k in set(own) - set(weights) if not (may_lack and k.startswith(may_lack)))
    unexpected = sorted(set(weights) - set(own))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} key(s), e.g. {missing[:3]}")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} key(s), e.g. {unexpected[:3]}")
        raise CheckpointError(f"{source} does not fit this model: " + "; ".join(parts)
                              + " (was it saved with another config or conditioning mode?)")
    for k, v in own.items():
        if k not in weights:
            weights = {**weights, k: v}
        elif tuple(weights[k].shape) != tuple(v.shape):
            raise CheckpointError(f"{source}: key {k!r} has shape {tuple(weights[k].shape)} in the checkpoint "
                                  f"but {tuple(v.shape)} in the model")
    model.load_state_dict({k: w.to(own[k].dtype) for k, w in weights.items()}, strict=True)


def load_checkpoint(path: Path | str, device: str | torch.device = "cpu", text_tokenizer=None):
    """A checkpoint directory -> WayvlaModel in eval mode on ``device``."""
    from wayvla_core.models.vla import WayvlaModel  # the model imports this module's neighbours only

    cfg = read_config(path)
    mcfg = config_from_dict(cfg["model"])
    try:
        stats = NormStats.from_dict(cfg["norm_stats"])
    except ValueError as e:
        raise CheckpointError(f"{Path(path) / CONFIG}: bad norm_stats ({e})") from None
    weights = read_weights(path)  # a truncated or corrupted file is said before a model is built for it
    tr = cfg.get("training", {})
    text = cfg.get("tokenizer", {}).get("text", {})
    if text_tokenizer is None and text.get("kind") == "SentencePieceTokenizer":
        from wayvla_core.models.text import SentencePieceTokenizer

        if not text.get("model_file"):
            raise CheckpointError(f"{Path(path) / CONFIG} names a SentencePiece tokenizer but no model file; "
                                  "pass text_tokenizer=SentencePieceTokenizer(<paligemma_tokenizer.model>, max_len)")
        text_tokenizer = SentencePieceTokenizer(text["model_file"], text["max_len"] or mcfg.max_text_len)
    model = WayvlaModel(mcfg, stats, np.asarray(cfg["sigma_delta"]), text_tokenizer=text_tokenizer,
                        fm_weight=tr.get("fm_weight", 1.7), knowledge_insulation=tr.get("knowledge_insulation", False))
    # expert.gate_offset: absent from checkpoints written before it existed, which all used the default (1)
    try:
        load_into(model, weights, source=str(Path(path) / WEIGHTS), may_lack=("expert.gate_offset",))
    except CheckpointError as e:  # the weights of another model than config.json's
        raise CheckpointError(f"{e}; {Path(path) / CONFIG} describes config {mcfg.name!r}, conditioning "
                              f"{mcfg.conditioning!r}") from None
    model.checkpoint_metadata = cfg.get("metadata", {})
    return model.to(device).eval()
