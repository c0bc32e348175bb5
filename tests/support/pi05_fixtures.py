"""Synthetic pi0.5 checkpoint directories that look like the real ones, at a width and depth CI can hold.

The key sets, dtypes and every non-width dimension are those of the two exports (read from their sources):

- openpi's PyTorch export (``examples/convert_jax_model_to_pytorch.py`` over ``PI0Pytorch(pi05=True)``):
  ``model.safetensors`` written by ``safetensors.torch.save_model`` after ``model.to(bfloat16)`` (every tensor
  bfloat16; the tied PaliGemma embedding kept under its alphabetically first name, ``paligemma.lm_head.weight``,
  with the dropped name in the file's metadata), ``config.json`` ``{action_dim, action_horizon,
  paligemma_variant, action_expert_variant, precision}``, and ``assets/<asset_id>/norm_stats.json``
  (``{"norm_stats": {"state": {mean, std, q01, q99}, "actions": {...}}}``, the robot's own dims).
- LeRobot's ``pi05`` policy (``PI05Policy.save_pretrained``): the same module under ``model.``, its bfloat16 mode
  keeping the vision tower, projector, norms and the flow projections in float32; ``config.json`` with
  ``"type": "pi05"`` and the features; ``policy_preprocessor.json`` whose ``normalizer_processor`` step names its
  state file ``policy_preprocessor_step_3_normalizer_processor.safetensors`` (``"<feature>.<stat>"`` tensors:
  ``observation.state.q01``, ``action.q99``, ...), and the postprocessor's unnormalizer the same way.

Fixed (non-width) dimensions: the 257,152-row vocabulary (PaliGemma's embedding, and the expert's unused LM head),
action_dim 32, 224 px images in 14 px patches (256 position embeddings), Gemma's head_dim 256 with one K/V head,
SigLIP's 72-wide heads, the adaRMS 3 x width modulation, ``state_proj`` only where asked (pi0 / older exports).
``FULL`` is the real size; ``key_shapes(FULL)`` is a shape table only (nothing allocated).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

OPENPI_ROOT, LEROBOT_ROOT = "", "model."
P = "paligemma_with_expert.paligemma."
E = "paligemma_with_expert.gemma_expert."


@dataclass(frozen=True)
class Pi05Dims:
    vocab: int = 257152
    action_dim: int = 32
    image_size: int = 224
    patch: int = 14
    head_dim: int = 256
    vision_head_dim: int = 72
    # reduced widths / depths by default
    vision_width: int = 72
    vision_depth: int = 1
    vision_mlp: int = 144
    width: int = 8
    depth: int = 2
    mlp: int = 16
    heads: int = 1
    expert_width: int = 4
    expert_mlp: int = 8
    expert_heads: int = 1


REDUCED = Pi05Dims()
FULL = replace(REDUCED, vision_width=1152, vision_depth=27, vision_mlp=4304, width=2048, depth=18, mlp=16384, heads=8,
               expert_width=1024, expert_mlp=4096, expert_heads=8)

# LeRobot's bfloat16 mode keeps these (substrings of names inside PaliGemmaWithExpertModel) in float32
LEROBOT_FLOAT32 = ("vision_tower", "multi_modal_projector", "input_layernorm", "post_attention_layernorm",
                   "model.norm")


def key_shapes(layout: str = "openpi", dims: Pi05Dims = REDUCED, *, precision: str = "bfloat16",
               state_proj: bool = False, vision_model: bool = True) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """{key: (shape, dtype)} of a pi0.5 export. ``vision_model=False``: the transformers 5 spelling of the tower."""
    root = {"openpi": OPENPI_ROOT, "lerobot": LEROBOT_ROOT}[layout]
    d = dims
    w, ew, vw, hd = d.width, d.expert_width, d.vision_width, d.head_dim
    out: dict[str, tuple[int, ...]] = {P + "lm_head.weight": (d.vocab, w)}
    lm = P + "model.language_model."
    for i in range(d.depth):
        pre = f"{lm}layers.{i}."
        out |= {pre + "input_layernorm.weight": (w,), pre + "post_attention_layernorm.weight": (w,),
                pre + "self_attn.q_proj.weight": (d.heads * hd, w), pre + "self_attn.k_proj.weight": (hd, w),
                pre + "self_attn.v_proj.weight": (hd, w), pre + "self_attn.o_proj.weight": (w, d.heads * hd),
                pre + "mlp.gate_proj.weight": (d.mlp, w), pre + "mlp.up_proj.weight": (d.mlp, w),
                pre + "mlp.down_proj.weight": (w, d.mlp)}
    out[lm + "norm.weight"] = (w,)
    out[P + "model.multi_modal_projector.linear.weight"] = (w, vw)
    out[P + "model.multi_modal_projector.linear.bias"] = (w,)
    v = P + "model.vision_tower." + ("vision_model." if vision_model else "")
    out |= {v + "embeddings.patch_embedding.weight": (vw, 3, d.patch, d.patch), v + "embeddings.patch_embedding.bias":
            (vw,), v + "embeddings.position_embedding.weight": ((d.image_size // d.patch) ** 2, vw)}
    for i in range(d.vision_depth):
        pre = f"{v}encoder.layers.{i}."
        for n in ("layer_norm1", "layer_norm2"):
            out |= {pre + n + ".weight": (vw,), pre + n + ".bias": (vw,)}
        for n in ("q_proj", "k_proj", "v_proj", "out_proj"):
            out |= {pre + f"self_attn.{n}.weight": (vw, vw), pre + f"self_attn.{n}.bias": (vw,)}
        out |= {pre + "mlp.fc1.weight": (d.vision_mlp, vw), pre + "mlp.fc1.bias": (d.vision_mlp,),
                pre + "mlp.fc2.weight": (vw, d.vision_mlp), pre + "mlp.fc2.bias": (vw,)}
    out |= {v + "post_layernorm.weight": (vw,), v + "post_layernorm.bias": (vw,)}
    out[E + "lm_head.weight"] = (d.vocab, ew)
    em = E + "model."
    for i in range(d.depth):
        pre = f"{em}layers.{i}."
        for n in ("input_layernorm", "post_attention_layernorm"):
            out |= {pre + n + ".dense.weight": (3 * ew, ew), pre + n + ".dense.bias": (3 * ew,)}
        out |= {pre + "self_attn.q_proj.weight": (d.expert_heads * hd, ew), pre + "self_attn.k_proj.weight": (hd, ew),
                pre + "self_attn.v_proj.weight": (hd, ew), pre + "self_attn.o_proj.weight": (ew, d.expert_heads * hd),
                pre + "mlp.gate_proj.weight": (d.expert_mlp, ew), pre + "mlp.up_proj.weight": (d.expert_mlp, ew),
                pre + "mlp.down_proj.weight": (ew, d.expert_mlp)}
    out |= {em + "norm.dense.weight": (3 * ew, ew), em + "norm.dense.bias": (3 * ew,)}
    flow = {"action_in_proj.weight": (ew, d.action_dim), "action_in_proj.bias": (ew,),
            "action_out_proj.weight": (d.action_dim, ew), "action_out_proj.bias": (d.action_dim,),
            "time_mlp_in.weight": (ew, ew), "time_mlp_in.bias": (ew,),
            "time_mlp_out.weight": (ew, ew), "time_mlp_out.bias": (ew,)}
    if state_proj:
        flow |= {"state_proj.weight": (ew, d.action_dim), "state_proj.bias": (ew,)}
    out |= flow

    def dtype(k: str) -> torch.dtype:
        if precision == "float32":
            return torch.float32
        if layout == "openpi":  # the converter's model.to(bfloat16): every tensor
            return torch.bfloat16
        if k in flow:  # outside PaliGemmaWithExpertModel: LeRobot leaves them float32
            return torch.float32
        return torch.float32 if any(s in k for s in LEROBOT_FLOAT32) else torch.bfloat16

    return {root + k: (s, dtype(k)) for k, s in out.items()}


def _tensor(key: str, shape: tuple[int, ...], dtype: torch.dtype, g: torch.Generator) -> torch.Tensor:
    if key.endswith(("layer_norm1.weight", "layer_norm2.weight", "post_layernorm.weight")):
        t = 1.0 + 0.02 * torch.randn(shape, generator=g)  # LayerNorm scales
    elif key.endswith("layernorm.weight") or key.endswith("norm.weight"):
        t = 0.1 * torch.randn(shape, generator=g)  # Gemma's zero-centred RMSNorm scales
    else:
        t = 0.05 * torch.randn(shape, generator=g)
    return t.to(dtype).contiguous()


def write_weights(path: Path, layout: str = "openpi", dims: Pi05Dims = REDUCED, seed: int = 0, **kw) -> Path:
    """model.safetensors of ``key_shapes`` with random values (and save_model's metadata for the tied pair)."""
    g = torch.Generator().manual_seed(seed)
    shapes = key_shapes(layout, dims, **kw)
    tensors = {k: _tensor(k, s, dt, g) for k, (s, dt) in shapes.items()}
    root = LEROBOT_ROOT if layout == "lerobot" else OPENPI_ROOT
    meta = {"format": "pt", root + P + "model.language_model.embed_tokens.weight": root + P + "lm_head.weight"}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=meta)
    return path


def robot_stats(n: int, seed: int = 0) -> dict[str, list[float]]:
    """openpi NormStats fields of an n-dim vector (joint positions in rad, then gripper widths in m)."""
    rng = np.random.default_rng(seed)
    q01 = -rng.uniform(0.5, 1.5, n)
    q99 = rng.uniform(0.5, 1.5, n)
    mean = (q01 + q99) / 2
    return {"mean": mean.tolist(), "std": ((q99 - q01) / 4).tolist(), "q01": q01.tolist(), "q99": q99.tolist()}


def write_openpi_dir(root: Path, dims: Pi05Dims = REDUCED, asset_ids: tuple[str, ...] = ("wayvla_dual_arm",),
                     stats_dim: int = 16, seed: int = 0, **kw) -> Path:
    """openpi's export directory: config.json, model.safetensors, assets/<asset_id>/norm_stats.json."""
    root.mkdir(parents=True, exist_ok=True)
    write_weights(root / "model.safetensors", "openpi", dims, seed, **kw)
    (root / "config.json").write_text(json.dumps({
        "action_dim": dims.action_dim, "action_horizon": 50, "paligemma_variant": "gemma_2b",
        "action_expert_variant": "gemma_300m", "precision": kw.get("precision", "bfloat16")}, indent=2))
    for k, asset in enumerate(asset_ids):
        f = root / "assets" / asset / "norm_stats.json"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"norm_stats": {"state": robot_stats(stats_dim, seed + k),
                                                "actions": robot_stats(stats_dim, seed + k)}}, indent=2))
    return root


LEROBOT_CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


def lerobot_config(dims: Pi05Dims, action: int, state: int, precision: str = "bfloat16") -> dict:
    feats = {f"observation.images.{c}": {"type": "VISUAL", "shape": [3, dims.image_size, dims.image_size]}
             for c in LEROBOT_CAMERAS}
    feats["observation.state"] = {"type": "STATE", "shape": [state]}
    return {
        "type": "pi05", "n_obs_steps": 1, "input_features": feats,
        "output_features": {"action": {"type": "ACTION", "shape": [action]}},
        "device": "cuda", "use_amp": False, "push_to_hub": False, "repo_id": None, "private": None, "tags": None,
        "license": None, "pretrained_path": None, "paligemma_variant": "gemma_2b",
        "action_expert_variant": "gemma_300m", "dtype": precision, "chunk_size": 50, "n_action_steps": 50,
        "max_state_dim": 32, "max_action_dim": dims.action_dim, "num_inference_steps": 10,
        "time_sampling_beta_alpha": 1.5, "time_sampling_beta_beta": 1.0, "time_sampling_scale": 0.999,
        "time_sampling_offset": 0.001, "min_period": 0.004, "max_period": 4.0, "image_resolution": [224, 224],
        "empty_cameras": 0, "tokenizer_max_length": 200,
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"},
        "gradient_checkpointing": False, "compile_model": False, "freeze_vision_encoder": False,
        "train_expert_only": False, "optimizer_lr": 2.5e-05,
    }


def _stats_tensors(name: str, n: int, seed: int) -> dict[str, torch.Tensor]:
    s = robot_stats(n, seed)
    out = {f"{name}.{k}": torch.tensor(v, dtype=torch.float32) for k, v in s.items()}
    out[f"{name}.min"] = out[f"{name}.q01"] - 0.1
    out[f"{name}.max"] = out[f"{name}.q99"] + 0.1
    for q in ("q10", "q50", "q90"):
        out[f"{name}.{q}"] = out[f"{name}.mean"].clone()
    return out


def write_lerobot_dir(root: Path, dims: Pi05Dims = REDUCED, action_dim: int = 16, state_dim: int = 16,
                      seed: int = 0, keys: str = "lerobot", stats: bool = True, **kw) -> Path:
    """A LeRobot pi05 policy directory. ``keys="openpi"``: LeRobot's hub base (``lerobot/pi05_base``) keeps
    openpi's key names in its weights."""
    root.mkdir(parents=True, exist_ok=True)
    write_weights(root / "model.safetensors", keys, dims, seed, **kw)
    (root / "config.json").write_text(json.dumps(lerobot_config(dims, action_dim, state_dim,
                                                                kw.get("precision", "bfloat16")), indent=2))
    norm = {"eps": 1e-08, "features": {"observation.state": {"type": "STATE", "shape": [state_dim]},
                                       "action": {"type": "ACTION", "shape": [action_dim]}},
            "norm_map": {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"}}
    pre_steps = [{"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
                 {"registry_name": "to_batch_processor", "config": {}},
                 {"registry_name": "relative_actions_processor", "config": {"enabled": False}},
                 {"registry_name": "normalizer_processor", "config": norm},
                 {"registry_name": "pi05_prepare_state_tokenizer_processor_step", "config": {"max_state_dim": 32}},
                 {"registry_name": "tokenizer_processor", "config": {"tokenizer_name": "google/paligemma-3b-pt-224",
                                                                     "max_length": 200, "padding_side": "right",
                                                                     "padding": "max_length"}},
                 {"registry_name": "device_processor", "config": {"device": "cuda"}}]
    post_steps = [{"registry_name": "unnormalizer_processor", "config": norm},
                  {"registry_name": "absolute_actions_processor", "config": {"enabled": False}},
                  {"registry_name": "device_processor", "config": {"device": "cpu"}}]
    if stats:
        pre_steps[3]["state_file"] = "policy_preprocessor_step_3_normalizer_processor.safetensors"
        post_steps[0]["state_file"] = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
        tensors = {**_stats_tensors("observation.state", state_dim, seed), **_stats_tensors("action", action_dim, seed)}
        for cam in LEROBOT_CAMERAS:  # image statistics ride along (IDENTITY: unused)
            tensors[f"observation.images.{cam}.mean"] = torch.full((3, 1, 1), 0.5)
            tensors[f"observation.images.{cam}.std"] = torch.full((3, 1, 1), 0.25)
        save_file(tensors, str(root / pre_steps[3]["state_file"]))
        post = {k: v for k, v in tensors.items() if k.startswith("action.")}
        save_file(post, str(root / post_steps[0]["state_file"]))
    (root / "policy_preprocessor.json").write_text(json.dumps({"name": "policy_preprocessor", "steps": pre_steps},
                                                              indent=2))
    (root / "policy_postprocessor.json").write_text(json.dumps({"name": "policy_postprocessor", "steps": post_steps},
                                                               indent=2))
    return root


SENTENCES = [
    "put the pepper in the box", "pick up the banana", "swap the pepper and the banana", "place the cup on the plate",
    "open the drawer", "close the drawer", "move the red block to the left", "stack the blue block on the green one",
    "lift the bowl", "push the button", "put the banana in the box and close the lid", "hand over the pepper",
]


def train_sentencepiece(path: Path, vocab_size: int = 96) -> Path:
    """A tiny SentencePiece model with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3), trained on the fly."""
    import sentencepiece as spm

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(SENTENCES * 4), model_writer=buf, vocab_size=vocab_size,
                                   model_type="unigram", pad_id=0, eos_id=1, bos_id=2, unk_id=3,
                                   character_coverage=1.0, hard_vocab_limit=False, minloglevel=2,
                                   user_defined_symbols=["\n"], remove_extra_whitespaces=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.getvalue())
    return path
