"""Load real checkpoints into the planner: PaliGemma (Hugging Face safetensors) and pi0.5 (openpi / LeRobot PyTorch).

Weights are never downloaded: a checkpoint is a local ``.safetensors`` file, or a directory holding
``model.safetensors`` or a sharded ``model.safetensors.index.json``.

Layouts, by the prefix in front of the names our modules share with HF Gemma / SigLIP:

    hf_paligemma (transformers < 4.52)   language_model.model.*  vision_tower.vision_model.*
                                         multi_modal_projector.linear.*  language_model.lm_head.weight
                 (transformers 5 save_pretrained writes these names, with the vision tower as vision_tower.*)
    hf_paligemma (transformers >= 4.52)  model.language_model.*  model.vision_tower.vision_model.*
                                         model.multi_modal_projector.linear.*  lm_head.weight
    openpi   P.model.language_model.*  P.model.vision_tower.vision_model.*  P.model.multi_modal_projector.linear.*
             P.lm_head.weight, with P = paligemma_with_expert.paligemma (openpi's convert_jax_model_to_pytorch.py)
    lerobot  openpi's names under ``model.`` (LeRobot's PI05Policy wraps the same module as ``self.model``)

Below the prefix the names are HF's and ours alike: ``embed_tokens``, ``layers.{i}.self_attn.{q,k,v,o}_proj``,
``layers.{i}.mlp.{gate,up,down}_proj``, ``layers.{i}.{input,post_attention}_layernorm``, ``norm``; SigLIP's
``embeddings.patch_embedding``, ``embeddings.position_embedding``, ``encoder.layers.{i}.{layer_norm1,
self_attn.{q,k,v,out}_proj, layer_norm2, mlp.fc1, mlp.fc2}``, ``post_layernorm``.

Conventions (as each source's modeling and conversion code has them):
- RMSNorm weights are stored as Gemma's zero-centred ``w`` of ``x * (1 + w)``, in all three sources and here;
  they are copied as they are.
- The LM head is tied to ``embed_tokens``. ``safetensors.save_model`` keeps one name of a tied pair, so a
  checkpoint may hold only ``lm_head.weight`` (HF) or ``paligemma.lm_head.weight`` (openpi/LeRobot); either is
  accepted as the embedding table.
- Embedding scale: every source stores the raw table. HF transformers 4.x multiplies *all* inputs by
  sqrt(width) inside ``GemmaModel`` and therefore divides image features by sqrt(width) first; transformers 5
  scales inside the word embedding (``GemmaTextScaledWordEmbedding``); openpi/LeRobot multiply only the
  language embeddings by sqrt(width). Net effect in all three, and here (``Gemma.embed`` scales, the vision
  projector does not): text x sqrt(width), image tokens as the projector gives them. No weight is rescaled.
- HF's PaliGemma config pads the vocabulary to 257,216 rows; the tokenizer has 257,152 ids, the size openpi
  uses and ours. Exactly 64 extra rows at the end are taken for that padding and dropped (and reported);
  any other row count is a mismatch.
- Tensors are cast to the model's parameter dtype (e.g. bfloat16 checkpoints into a float32 model).
- Ours only: ``first_query`` and ``first_query_gate`` (Block-AR) keep their initialization; the gate is zero,
  so a freshly loaded model computes exactly the pretrained PaliGemma on the first block's state ids.
- The pi0.5 action expert (``paligemma_with_expert.gemma_expert.model.*``) is read by ``expert_tensors``; its
  AdaRMS norms use openpi's ``x + y * gate`` (no +1), i.e. ``AdaRMSNorm(gate_offset=0.0)``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open
from torch import nn

HF_VOCAB_PAD = 64  # HF's PaliGemma embedding has 257,216 rows for the 257,152-id tokenizer

_OPENPI = "paligemma_with_expert.paligemma."
# layout -> candidates of (language model prefix, vision prefixes, projector prefix, lm_head names); the vision
# tower is found under the first of its prefixes that holds ``embeddings.patch_embedding.weight``.
_PREFIXES: dict[str, list[tuple[str, tuple[str, ...], str, list[str]]]] = {
    "hf_paligemma": [
        ("language_model.model.", ("vision_tower.vision_model.", "vision_tower."), "multi_modal_projector.linear.",
         ["language_model.lm_head.weight"]),
        ("model.language_model.", ("model.vision_tower.vision_model.", "model.vision_tower."),
         "model.multi_modal_projector.linear.", ["lm_head.weight"]),
    ],
    "openpi": [
        (_OPENPI + "model.language_model.", (_OPENPI + "model.vision_tower.vision_model.",),
         _OPENPI + "model.multi_modal_projector.linear.", [_OPENPI + "lm_head.weight"]),
    ],
    "lerobot": [
        ("model." + _OPENPI + "model.language_model.", ("model." + _OPENPI + "model.vision_tower.vision_model.",),
         "model." + _OPENPI + "model.multi_modal_projector.linear.", ["model." + _OPENPI + "lm_head.weight"]),
    ],
}
LAYOUTS = tuple(_PREFIXES)


class CheckpointError(ValueError):
    """A checkpoint does not fit the model: names the key and the shapes."""


@dataclass
class LoadReport:
    layout: str
    files: list[str]
    loaded: int = 0  # tensors copied
    source_dtypes: set[str] = field(default_factory=set)
    notes: list[str] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)  # checkpoint keys outside the planner (expert, projections)


class _Checkpoint:
    """Lazy view of one or more safetensors files: key -> (file, shape, dtype), tensors read on demand."""

    def __init__(self, path: str | Path):
        p = Path(path)
        if p.is_dir():
            index = p / "model.safetensors.index.json"
            if index.exists():
                files = sorted({p / f for f in json.loads(index.read_text())["weight_map"].values()})
            elif (p / "model.safetensors").exists():
                files = [p / "model.safetensors"]
            else:
                files = sorted(p.glob("*.safetensors"))
        else:
            files = [p]
        if not files or not all(f.is_file() for f in files):
            raise FileNotFoundError(f"no safetensors checkpoint at {p} (expected a .safetensors file or a directory "
                                    "with model.safetensors / model.safetensors.index.json)")
        self.files = [str(f) for f in files]
        self.meta: dict[str, tuple[str, tuple[int, ...], str]] = {}
        for f in self.files:
            with safe_open(f, framework="pt") as h:
                for k in h.keys():
                    s = h.get_slice(k)
                    self.meta[k] = (f, tuple(s.get_shape()), str(s.get_dtype()))

    def shape(self, key: str) -> tuple[int, ...]:
        return self.meta[key][1]

    def get(self, key: str) -> torch.Tensor:
        with safe_open(self.meta[key][0], framework="pt") as h:
            return h.get_tensor(key)


def _detect(ck: _Checkpoint, layout: str) -> tuple[str, tuple[str, str, str, list[str]]]:
    """-> (layout name, (language model prefix, vision prefix, projector prefix, lm_head names))."""
    layouts = LAYOUTS if layout == "auto" else (layout,)
    if layout != "auto" and layout not in _PREFIXES:
        raise ValueError(f"unknown checkpoint layout {layout!r}; known: {', '.join(LAYOUTS)} or 'auto'")
    for name in layouts:
        for lm, visions, proj, heads in _PREFIXES[name]:
            if any(k.startswith(lm + "layers.") for k in ck.meta):
                vis = next((v for v in visions if v + "embeddings.patch_embedding.weight" in ck.meta), visions[0])
                return name, (lm, vis, proj, heads)
    sample = ", ".join(sorted(ck.meta)[:5])
    raise CheckpointError(f"checkpoint matches none of the layouts {list(layouts)} (no '<prefix>layers.*' language "
                          f"model keys); first keys: {sample}")


def planner_key_map(model: nn.Module, prefixes: tuple[str, str, str, list[str]]) -> dict[str, str]:
    """Our planner parameter name -> checkpoint key, for the vision tower, projector and language model."""
    lm, vis, proj, _ = prefixes
    out: dict[str, str] = {}
    for name, _ in model.named_parameters():
        if name.startswith("vision.vision_model."):
            out[name] = vis + name[len("vision.vision_model.") :]
        elif name.startswith("vision.projector."):
            out[name] = proj + name[len("vision.projector.") :]
        elif name.startswith("backbone."):
            out[name] = lm + name[len("backbone.") :]
    return out


def load_planner_weights(model: nn.Module, path: str | Path, layout: str = "auto") -> LoadReport:
    """Copy a PaliGemma / pi0.5 checkpoint into ``model`` (a ``PlannerModel``), after checking every key and shape.

    Raises ``CheckpointError`` naming the key and both shapes on any mismatch, or the key on a missing one;
    nothing is copied unless everything fits.
    """
    ck = _Checkpoint(path)
    name, prefixes = _detect(ck, layout)
    report = LoadReport(layout=name, files=ck.files)
    params = dict(model.named_parameters())
    kmap = planner_key_map(model, prefixes)
    plan: list[tuple[str, str, slice | None]] = []  # (ours, theirs, row slice)
    for ours, theirs in kmap.items():
        want = tuple(params[ours].shape)
        if theirs not in ck.meta and ours == "backbone.embed_tokens.weight":
            tied = [k for k in prefixes[3] if k in ck.meta]
            if tied:
                report.notes.append(f"embedding read from the tied LM head {tied[0]!r}")
                theirs = tied[0]
        if theirs not in ck.meta:
            raise CheckpointError(
                f"checkpoint ({name} layout) lacks key {theirs!r}, needed for {ours!r} of shape {want}"
            )
        have = ck.shape(theirs)
        rows = None
        if have != want and ours == "backbone.embed_tokens.weight" and have[1:] == want[1:] and have[0] > want[0]:
            if have[0] - want[0] != HF_VOCAB_PAD:
                raise CheckpointError(f"key {theirs!r} has shape {have}; the model expects {want} (vocabulary "
                                      f"{have[0]} != {want[0]})")
            rows = slice(0, want[0])
            report.notes.append(f"dropped the {have[0] - want[0]} HF vocabulary padding rows of {theirs!r}")
        elif have != want:
            raise CheckpointError(f"key {theirs!r} has shape {have}; the model expects {want} for {ours!r}")
        plan.append((ours, theirs, rows))
    with torch.no_grad():
        for ours, theirs, rows in plan:
            t = ck.get(theirs)
            report.source_dtypes.add(str(t.dtype).replace("torch.", ""))
            if rows is not None:
                t = t[rows]
            params[ours].copy_(t.to(params[ours].dtype))
            report.loaded += 1
    used = {t for _, t, _ in plan}
    report.unused = sorted(k for k in ck.meta if k not in used and k not in prefixes[3])
    return report


def expert_tensors(path: str | Path, layout: str = "auto") -> dict[str, torch.Tensor]:
    """The pi0.5 action expert's tensors (openpi / LeRobot layouts), keyed below ``gemma_expert.model.``
    (e.g. ``layers.0.input_layernorm.dense.weight``), plus the flow projections (``action_in_proj.weight``,
    ``time_mlp_in.weight``, ...) under their own names."""
    ck = _Checkpoint(path)
    name, _ = _detect(ck, layout)
    if name == "hf_paligemma":
        raise CheckpointError("a PaliGemma checkpoint has no action expert; use an openpi or LeRobot pi0.5 checkpoint")
    root = "model." if name == "lerobot" else ""
    exp = root + "paligemma_with_expert.gemma_expert.model."
    out = {k[len(exp) :]: ck.get(k) for k in ck.meta if k.startswith(exp)}
    for k in ck.meta:
        rest = k[len(root) :] if k.startswith(root) else None
        if rest and rest.split(".")[0] in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"):
            out[rest] = ck.get(k)
    if not out:
        raise CheckpointError(f"checkpoint ({name} layout) has no keys under {exp!r}")
    return out
