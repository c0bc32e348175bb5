"""Checkpoint directories: ``model.safetensors`` (weights, fp32 or fp16) + ``config.json`` (everything else).

config.json holds the model config, the robot profile, the action normalization statistics, σ_Δ, the tokenizer
settings, the training switches and metadata (command, data seed, git revision, time). A checkpoint is a local
path; nothing is downloaded. Loading checks every key and shape and says which one is wrong.

pi0.5 directories load too (``checkpoint_kind``, ``load_pi05_checkpoint``): openpi's PyTorch export
(``convert_jax_model_to_pytorch.py``: config.json, model.safetensors, assets/<asset_id>/norm_stats.json) and a
LeRobot ``pi05`` policy (config.json ``"type": "pi05"``, model.safetensors, policy_preprocessor.json and its
normalizer state), for a robot profile the user names.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from wayvla_core.models.configs import VisionConfig, WayvlaConfig
from wayvla_core.models.gemma import GemmaConfig
from wayvla_core.models.weights import CheckpointError as _WeightsError
from wayvla_core.tokenizer import NormStats

WEIGHTS, CONFIG = "model.safetensors", "config.json"
FORMAT, VERSION = "wayvla-checkpoint", 1


class CheckpointError(_WeightsError):
    """A checkpoint that cannot be used as it is (corrupted, incomplete, or for another model); the weight loader's
    errors (``models.weights.CheckpointError``) are its base, so one ``except`` catches both."""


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


# --- pi0.5 checkpoint directories (openpi's PyTorch export, LeRobot's pi05 policy) -----------------------------------
OPENPI, LEROBOT, WAYVLA = "openpi", "lerobot", "wayvla"
LEROBOT_PRE, LEROBOT_POST = "policy_preprocessor.json", "policy_postprocessor.json"
PI05_TEXT_LEN = 200  # openpi's max_token_len for pi05 (Pi0Config), LeRobot's tokenizer_max_length


class NoNormStats(CheckpointError):
    """A pi0.5 directory without statistics for the robot (a base checkpoint): fine-tune on the robot's bags."""


def _json(path: Path) -> dict:
    try:
        out = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} is corrupted (not valid JSON: {e})") from None
    if not isinstance(out, dict):
        raise CheckpointError(f"{path} holds {type(out).__name__}, not a JSON object")
    return out


def checkpoint_kind(path: Path | str) -> str:
    """What a checkpoint directory is: ``wayvla`` (ours), ``openpi`` (openpi's PyTorch export: config.json with
    ``action_dim``, model.safetensors, assets/<asset_id>/norm_stats.json) or ``lerobot`` (a LeRobot ``pi05`` policy:
    config.json with ``"type": "pi05"``, model.safetensors, policy_preprocessor.json + its normalizer state).
    Anything else raises, saying what the directory holds and what was expected."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"checkpoint directory {p} does not exist")
    if not p.is_dir():
        raise CheckpointError(f"{p} is a file; a checkpoint is a directory")
    cfg = _json(p / CONFIG) if (p / CONFIG).is_file() else {}
    if cfg.get("format") == FORMAT:
        return WAYVLA
    kind = cfg.get("type")
    if kind == "pi05":
        return LEROBOT
    if isinstance(kind, str) and kind:
        raise CheckpointError(f"{p / CONFIG} is a LeRobot {kind!r} policy; wayvla starts from pi0.5 (type 'pi05') "
                              "checkpoints only")
    if "action_dim" in cfg and ("paligemma_variant" in cfg or "action_expert_variant" in cfg):
        return OPENPI
    if not cfg and (p / LEROBOT_PRE).is_file():
        return LEROBOT
    if not cfg and (p / WEIGHTS).is_file() and (p / "assets").is_dir():
        return OPENPI
    if (p / "params").is_dir() and not (p / WEIGHTS).exists():
        raise CheckpointError(f"{p} is an openpi JAX (orbax) checkpoint (params/); convert it to PyTorch first with "
                              "openpi's examples/convert_jax_model_to_pytorch.py --checkpoint_dir "
                              f"{p} --config_name <its config, e.g. pi05_droid> --output_path <DIR>")
    if (p / "pretrained_model").is_dir():
        raise CheckpointError(f"{p} is a LeRobot training checkpoint; the policy is in {p / 'pretrained_model'}")
    held = ", ".join(sorted(x.name + ("/" if x.is_dir() else "") for x in p.iterdir())[:12]) or "nothing"
    raise CheckpointError(
        f"{p} is not a checkpoint directory wayvla knows: a wayvla checkpoint has {CONFIG} with format {FORMAT!r}; "
        f"an openpi pi0.5 PyTorch export has {CONFIG} with action_dim and paligemma_variant, {WEIGHTS} and "
        f"assets/<asset_id>/norm_stats.json; a LeRobot pi05 policy has {CONFIG} with \"type\": \"pi05\", {WEIGHTS} "
        f"and {LEROBOT_PRE}. It holds: {held}")


def pi05_asset_ids(path: Path | str) -> list[str]:
    """The asset ids of an openpi directory: every ``assets/<asset_id>/norm_stats.json`` (ids may hold a slash,
    e.g. ``physical-intelligence/libero``)."""
    assets = Path(path) / "assets"
    return sorted(str(f.parent.relative_to(assets)) for f in assets.rglob("norm_stats.json")) if assets.is_dir() else []


def _lerobot_stats_file(path: Path, pipeline: str, registry: str) -> Path | None:
    cfg_file = path / pipeline
    if cfg_file.is_file():
        for step in _json(cfg_file).get("steps", []):
            name = step.get("registry_name") or step.get("class", "")
            if (name == registry or name.endswith(registry.title().replace("_", ""))) and step.get("state_file"):
                f = path / step["state_file"]
                if not f.is_file():
                    raise CheckpointError(f"{cfg_file} names the normalizer state {step['state_file']}, which is "
                                          f"missing from {path}")
                return f
    found = sorted(path.glob(f"{pipeline[:-5]}_step_*_{registry}.safetensors"))
    return found[0] if found else None


def read_pi05_norm_stats(path: Path | str, profile, asset_id: str | None = None) -> tuple[NormStats, str, int]:
    """(NormStats of the action vector, where they came from, their size) from a pi0.5 directory's own statistics.

    openpi: ``assets/<asset_id>/norm_stats.json``, entry ``actions`` (q01/q99, pi0.5's quantile normalization);
    ``asset_id`` picks one when the directory holds several. LeRobot: the ``action.q01`` / ``action.q99`` tensors of
    the ``normalizer_processor`` step of ``policy_preprocessor.json`` (else the postprocessor's unnormalizer).
    The state block uses the same statistics (one NormStats for the action / state vector). Raises ``NoNormStats``
    when there are none, ``CheckpointError`` naming the file and both sizes when the robot's joint count differs."""
    from wayvla_core.profiles import get_profile

    p = Path(path)
    prof = get_profile(profile) if isinstance(profile, str) else profile
    kind = checkpoint_kind(p)
    if kind == OPENPI:
        ids = pi05_asset_ids(p)
        if asset_id is None:
            if not ids:
                raise NoNormStats(f"{p} has no assets/<asset_id>/norm_stats.json: no statistics for any robot; "
                                  "fine-tune on your robot's bags (wayvla-train computes them)")
            if len(ids) > 1:
                raise CheckpointError(f"{p} holds statistics of several robots ({', '.join(ids)}); name one: "
                                      f"'{p}#<asset_id>' (e.g. '{p}#{ids[0]}')")
            asset_id = ids[0]
        f = p / "assets" / asset_id / "norm_stats.json"
        if not f.is_file():
            raise CheckpointError(f"{p} has no assets/{asset_id}/norm_stats.json; its asset ids: "
                                  f"{', '.join(ids) or 'none'}")
        data = _json(f)
        stats = data.get("norm_stats", data)
        if "actions" not in stats:
            raise CheckpointError(f"{f} has no 'actions' statistics (entries: {', '.join(stats)})")
        act = stats["actions"]
        if act.get("q01") is None or act.get("q99") is None:
            have = ", ".join(k for k in act if act[k] is not None)
            raise CheckpointError(f"{f}: 'actions' has no q01/q99 (only {have}): pi0.5 normalizes by quantiles; "
                                  "recompute the statistics with openpi's "
                                  "scripts/compute_norm_stats.py, or fine-tune on your bags")
        source = f"{f} ('actions')"
        try:
            ns = NormStats.for_profile(act["q01"], act["q99"], prof, source)
        except ValueError as e:
            raise CheckpointError(str(e)) from None
        return ns, source, len(act["q01"])
    if kind == LEROBOT:
        if asset_id is not None:
            raise CheckpointError(f"{p} is a LeRobot policy with one set of statistics; '#{asset_id}' names an openpi "
                                  "asset id")
        for pipeline, registry in ((LEROBOT_PRE, "normalizer_processor"), (LEROBOT_POST, "unnormalizer_processor")):
            f = _lerobot_stats_file(p, pipeline, registry)
            if f is None:
                continue
            from safetensors.torch import load_file as _load

            try:
                t = _load(str(f))
            except (SafetensorError, OSError, ValueError, RuntimeError) as e:
                raise CheckpointError(f"{f} is corrupted or not a safetensors file ({e})") from None
            if "action.q01" in t and "action.q99" in t:
                source = f"{f} (action.q01 / action.q99)"
                try:
                    ns = NormStats.for_profile(t["action.q01"].double().numpy(), t["action.q99"].double().numpy(),
                                               prof, source)
                except ValueError as e:
                    raise CheckpointError(str(e)) from None
                return ns, source, int(t["action.q01"].numel())
            if any(k.startswith("action.") for k in t):
                raise CheckpointError(f"{f} has action statistics {sorted(k for k in t if k.startswith('action.'))} "
                                      "but no action.q01 / action.q99: pi0.5 normalizes by quantiles; recompute the "
                                      "dataset's quantile statistics, or fine-tune on your bags")
        raise NoNormStats(f"{p} has no action statistics ({LEROBOT_PRE} names no normalizer_processor state with "
                          "action.q01 / action.q99): fine-tune on your robot's bags (wayvla-train computes them)")
    raise CheckpointError(f"{p} is a wayvla checkpoint; its statistics are in {CONFIG}")


@dataclass
class Pi05Directory:
    """What a pi0.5 checkpoint directory says about itself, beside the weights."""

    path: Path
    kind: str  # "openpi" | "lerobot"
    config: dict
    padded_action_dim: int | None  # openpi's action_dim / LeRobot's max_action_dim (32)
    trained_action_dim: int | None  # LeRobot's output_features.action.shape
    max_text_len: int
    notes: list[str]


def read_pi05_directory(path: Path | str) -> Pi05Directory:
    p = Path(path)
    kind = checkpoint_kind(p)
    if kind == WAYVLA:
        raise CheckpointError(f"{p} is a wayvla checkpoint (load_checkpoint), not a pi0.5 export")
    if not (p / WEIGHTS).is_file() and not (p / (WEIGHTS + ".index.json")).is_file():
        raise FileNotFoundError(f"{kind} checkpoint {p} lacks {WEIGHTS} (the PyTorch weights)")
    cfg = _json(p / CONFIG) if (p / CONFIG).is_file() else {}
    notes: list[str] = []
    if kind == OPENPI:
        padded, trained, text = cfg.get("action_dim"), None, PI05_TEXT_LEN
        if cfg:
            notes.append(f"openpi export: {cfg.get('paligemma_variant')} + {cfg.get('action_expert_variant')}, "
                         f"action_dim {cfg.get('action_dim')}, action_horizon {cfg.get('action_horizon')}, "
                         f"{cfg.get('precision', '?')} weights")
    else:
        padded = cfg.get("max_action_dim")
        shape = (cfg.get("output_features", {}).get("action") or {}).get("shape")
        trained = int(shape[0]) if shape else None
        text = int(cfg.get("tokenizer_max_length") or PI05_TEXT_LEN)
        cams = [k.split(".")[-1] for k, v in (cfg.get("input_features") or {}).items()
                if (v or {}).get("type") == "VISUAL"]
        mapping = (cfg.get("normalization_mapping") or {}).get("ACTION")
        notes.append(f"LeRobot pi05 policy: dtype {cfg.get('dtype', '?')}, chunk_size {cfg.get('chunk_size')}, "
                     f"actions {trained} dims (padded to {padded}), cameras {cams or '?'}")
        if mapping not in (None, "QUANTILES"):
            notes.append(f"its actions were normalized with {mapping}; this model normalizes by the q01/q99 "
                         "quantiles (pi0.5's default)")
    return Pi05Directory(p, kind, cfg, int(padded) if padded else None, trained, text, notes)


@dataclass
class Pi05Start:
    """What a pi0.5 directory gives a model before its weights: the config its shapes spell, the statistics, the
    instruction tokenizer, the notes of the report. ``load_pi05_weights`` then fills a model built from it."""

    directory: Pi05Directory
    index: Any  # models.weights.CheckpointIndex
    layout: str  # the weights' key layout: "openpi" | "lerobot"
    config: WayvlaConfig
    stats: NormStats
    stats_from_checkpoint: bool
    trained_action_dim: int | None
    text_tokenizer: Any
    notes: list[str]


def prepare_pi05(path: Path | str, profile: str = "dual_arm", asset_id: str | None = None, text_tokenizer=None,
                 cameras: tuple[str, ...] | None = None, conditioning: str = "ngm",
                 require_stats: bool = True) -> Pi05Start:
    """Read a pi0.5 directory (see ``load_pi05_checkpoint``) without reading a weight."""
    from wayvla_core.models import weights as W
    from wayvla_core.models.text import SentencePieceTokenizer, find_paligemma_tokenizer
    from wayvla_core.models.vla import default_norm_stats

    d = read_pi05_directory(path)
    idx = W.CheckpointIndex(d.path)
    layout = W.detect_layout(idx)
    if layout == "hf_paligemma":
        raise CheckpointError(f"{d.path / WEIGHTS} holds a PaliGemma checkpoint's keys, not pi0.5's")
    arch = W.pi05_arch(idx, layout)
    if d.padded_action_dim is not None and arch.action_dim != d.padded_action_dim:
        key = W._root(layout) + "action_in_proj.weight"
        raise CheckpointError(f"{d.path / CONFIG} says the actions are padded to {d.padded_action_dim} but {key} "
                              f"{idx.shape(key)} takes {arch.action_dim}: config and weights disagree")
    cfg = W.pi05_config(idx, profile, layout, cameras=cameras, conditioning=conditioning, max_text_len=d.max_text_len)
    notes = [f"pi0.5 checkpoint {d.path}: {d.kind} directory, {layout} keys, config {cfg.name} for robot {profile} "
             f"(cameras {', '.join(cfg.cameras)})", *d.notes]
    trained, from_ckpt = d.trained_action_dim, True
    try:
        stats, source, n = read_pi05_norm_stats(d.path, profile, asset_id)
        notes.append(f"normalization from {source}")
        trained = trained if trained is not None else n
    except NoNormStats as e:
        if require_stats:
            raise
        stats, from_ckpt = default_norm_stats(profile), False
        notes.append(f"no statistics of this robot ({e}); normalization from the robot's joint limits until "
                     "fine-tuning computes them")
    if text_tokenizer is None:
        text_tokenizer = SentencePieceTokenizer(find_paligemma_tokenizer(d.path), cfg.max_text_len)
    notes.append(f"instruction tokenizer: {getattr(text_tokenizer, 'model_file', type(text_tokenizer).__name__)}")
    return Pi05Start(d, idx, layout, cfg, stats, from_ckpt, trained, text_tokenizer, notes)


def load_pi05_weights(model, start: Pi05Start, dry_run: bool = False) -> list[str]:
    """Planner and expert weights of ``start``'s checkpoint into ``model`` (a WayvlaModel of ``start.config``, of any
    statistics, e.g. a fine-tune's own), after checking both on shapes; -> the load report's lines. ``dry_run``:
    the checks only (a ``meta``-device model works)."""
    from wayvla_core.models import weights as W

    d, idx, layout = start.directory, start.index, start.layout
    src = f"{d.path} ({d.kind}; {'its config.json' if d.trained_action_dim is not None else 'its statistics'})"
    pplan, prep = W.plan_planner_load(model.planner, idx, layout)
    eplan, erep = W.plan_expert_load(model.expert, idx, layout, start.trained_action_dim, source_name=src)
    verb = "would copy" if dry_run else "copied"
    if not dry_run:
        W._copy(dict(model.planner.named_parameters()), idx, pplan, prep)
        W._copy(dict(model.expert.named_parameters()), idx, eplan, erep)
        W._to_openpi_gates(model.expert)
    dtypes = sorted({idx.meta[t][2] for _, t, _ in pplan + eplan})
    fresh = ", ".join(sorted({k.split(".")[0] for k in erep.kept_init if k != "gate_offset"}))
    return [f"planner: {verb} {len(pplan)} tensors ({'/'.join(dtypes)})", *prep.notes,
            f"expert: {verb} {len(eplan)} tensors", *erep.notes,
            "expert: AdaRMS gates as openpi's x + y·gate (gate_offset 0); the action tokens' type embedding zeroed; "
            f"kept at init (no pi0.5 counterpart): {fresh}"]


def load_pi05_checkpoint(path: Path | str, profile: str = "dual_arm", asset_id: str | None = None,
                         text_tokenizer=None, cameras: tuple[str, ...] | None = None, conditioning: str = "ngm",
                         device: str | torch.device = "cpu", require_stats: bool = True):
    """An openpi / LeRobot pi0.5 checkpoint directory -> WayvlaModel for a robot profile, in eval mode.

    The architecture comes from the weights' shapes (``weights.pi05_config``), the normalization from the
    directory's own statistics (``read_pi05_norm_stats``; ``require_stats=False`` falls back to the robot's limits,
    for a base checkpoint about to be fine-tuned), the instruction tokenizer from PaliGemma's SentencePiece model
    (``models.text.find_paligemma_tokenizer``). Planner and expert are checked on shapes first, then copied; the
    load report is ``model.load_report`` (lines) and ``model.checkpoint_metadata["load_report"]``."""
    from wayvla_core.models.vla import WayvlaModel

    start = prepare_pi05(path, profile, asset_id, text_tokenizer, cameras, conditioning, require_stats)
    model = WayvlaModel(start.config, start.stats, text_tokenizer=start.text_tokenizer)
    lines = start.notes + load_pi05_weights(model, start)
    model.load_report = lines
    model.checkpoint_metadata = {"pi05_checkpoint": str(start.directory.path), "kind": start.directory.kind,
                                 "layout": start.layout, "asset_id": asset_id, "load_report": lines}
    return model.to(device).eval()


def check_pi05_checkpoint(path: Path | str, profile: str = "dual_arm", asset_id: str | None = None,
                          require_stats: bool = True) -> list[str]:
    """Every check of ``load_pi05_checkpoint`` without reading a weight (a ``meta``-device model): fast and light
    at pi0.5's full size. -> the report's lines; raises what the load would raise."""
    from wayvla_core.models.vla import WayvlaModel

    start = prepare_pi05(path, profile, asset_id, require_stats=require_stats)
    with torch.device("meta"):
        model = WayvlaModel(start.config, start.stats, text_tokenizer=start.text_tokenizer)
    return start.notes + load_pi05_weights(model, start, dry_run=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m wayvla_core.checkpoint DIR[#ASSET_ID] --profile dual_arm``: does a checkpoint fit this robot?"""
    import argparse

    from wayvla_core.profiles import profile_names

    ap = argparse.ArgumentParser(prog="python -m wayvla_core.checkpoint",
                                 description="Check a checkpoint directory for a robot: a wayvla one, or an openpi / "
                                             "LeRobot pi0.5 one (its weights on shapes, statistics and tokenizer).")
    ap.add_argument("checkpoint", help="checkpoint directory; DIR#ASSET_ID picks an openpi asset's statistics")
    ap.add_argument("--profile", default="dual_arm", choices=profile_names(), help="robot profile")
    ap.add_argument("--load", action="store_true", help="load the weights too (the whole model in memory)")
    ap.add_argument("--no-stats", action="store_true",
                    help="a base checkpoint without this robot's statistics (fine-tuning computes them)")
    a = ap.parse_args(argv)
    path, asset = a.checkpoint, None
    if "#" in path and not Path(path).is_dir():
        path, _, asset = path.rpartition("#")
    try:
        if checkpoint_kind(path) == WAYVLA:
            if asset:
                raise CheckpointError(f"'#{asset}' names an openpi asset id; {path} is a wayvla checkpoint")
            m = load_checkpoint(path)
            if m.cfg.profile != a.profile:
                raise CheckpointError(f"{path} is a checkpoint of robot profile {m.cfg.profile!r}, not {a.profile!r}")
            lines = [f"wayvla checkpoint {path}: config {m.cfg.name}, robot {m.cfg.profile}, cameras "
                     f"{', '.join(m.cfg.cameras)}, conditioning {m.cfg.conditioning}"]
        elif a.load:
            lines = load_pi05_checkpoint(path, a.profile, asset, require_stats=not a.no_stats).load_report
        else:
            lines = check_pi05_checkpoint(path, a.profile, asset, require_stats=not a.no_stats)
    except (CheckpointError, OSError, RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    print(f"ok: {a.checkpoint} fits robot profile {a.profile!r}; serve it with checkpoint:={a.checkpoint}")
    return 0


if __name__ == "__main__":
    from wayvla_core.checkpoint import main as _main  # the module's own classes, not __main__'s copies

    sys.exit(_main())
