"""Load real checkpoints: PaliGemma (Hugging Face safetensors) into the planner, and pi0.5 (openpi / LeRobot
PyTorch exports) into the planner and the action expert.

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
    lerobot  openpi's names under ``model.`` (LeRobot's PI05Policy wraps the same module as ``self.model``;
             LeRobot's own ``lerobot/pi05_base`` file keeps openpi's names, which is the openpi layout here)

openpi and LeRobot checkpoints saved with transformers 5 may spell the vision tower without ``vision_model.``;
both spellings are accepted.

Below the prefix the names are HF's and ours alike: ``embed_tokens``, ``layers.{i}.self_attn.{q,k,v,o}_proj``,
``layers.{i}.mlp.{gate,up,down}_proj``, ``layers.{i}.{input,post_attention}_layernorm``, ``norm``; SigLIP's
``embeddings.patch_embedding``, ``embeddings.position_embedding``, ``encoder.layers.{i}.{layer_norm1,
self_attn.{q,k,v,out}_proj, layer_norm2, mlp.fc1, mlp.fc2}``, ``post_layernorm``.

The pi0.5 part (openpi ``PI0Pytorch`` with ``pi05=True``, LeRobot ``PI05Pytorch``), with R = ``""`` (openpi) or
``"model."`` (lerobot), W the expert width (1024), A = 32 openpi's padded ``action_dim``:

    R.paligemma_with_expert.gemma_expert.model.layers.{i}.{input,post_attention}_layernorm.dense.{weight,bias}
                                       [3W, W], [3W]   adaRMS: (scale, shift, gate) = dense(cond)
    R.paligemma_with_expert.gemma_expert.model.layers.{i}.self_attn.{q,k,v,o}_proj.weight, mlp.{gate,up,down}_proj
    R.paligemma_with_expert.gemma_expert.model.norm.dense.{weight,bias}
    R.paligemma_with_expert.gemma_expert.lm_head.weight [257152, W]  (the expert's never-used LM head: openpi sets
                                       its ``embed_tokens`` to None, the head stays in the state dict; not loaded)
    R.action_in_proj  [W, 32] + [W]    R.action_out_proj [32, W] + [32]    R.time_mlp_in / R.time_mlp_out [W, W] + [W]
    R.state_proj      [W, 32] + [W]    pi0 and older exports only (pi0.5 puts the state into the prompt)

Conventions (as each source's modeling and conversion code has them):
- RMSNorm weights are stored as Gemma's zero-centred ``w`` of ``x * (1 + w)``, in all three sources and here;
  they are copied as they are.
- The LM head is tied to ``embed_tokens``. ``safetensors.save_model`` keeps the alphabetically first name of a tied
  pair, so openpi / LeRobot files hold only ``paligemma.lm_head.weight`` (HF may hold either); either is
  accepted as the embedding table.
- Embedding scale: every source stores the raw table. HF transformers 4.x multiplies *all* inputs by
  sqrt(width) inside ``GemmaModel`` and therefore divides image features by sqrt(width) first; transformers 5
  scales inside the word embedding (``GemmaTextScaledWordEmbedding``); openpi/LeRobot multiply only the
  language embeddings by sqrt(width). Net effect in all three, and here (``Gemma.embed`` scales, the vision
  projector does not): text x sqrt(width), image tokens as the projector gives them. No weight is rescaled.
- HF's PaliGemma config pads the vocabulary to 257,216 rows; the tokenizer has 257,152 ids, the size openpi
  uses and ours. Exactly 64 extra rows at the end are taken for that padding and dropped (and reported);
  any other row count is a mismatch.
- Tensors are cast to the model's parameter dtype (e.g. bfloat16 checkpoints into a float32 model); openpi's
  converter writes everything in bfloat16, LeRobot's bfloat16 mode keeps the vision tower, projector, norms and
  the flow projections in float32.
- Ours only: ``first_query`` and ``first_query_gate`` (Block-AR) keep their initialization; the gate is zero,
  so a freshly loaded model computes exactly the pretrained PaliGemma on the first block's state ids.
- Action padding: openpi (``PadStatesAndActions``) and LeRobot (``pad_vector``) append zeros to a robot's A
  action dims up to ``action_dim`` = 32, so a robot's dims are the first A. ``action_in_proj`` keeps its first A
  input columns, ``action_out_proj`` (and ``state_proj``) its first A output rows / input columns and bias
  entries; what is dropped is that padding (the load report says so, and compares A with the action size the
  checkpoint says it was trained on, where its directory records one).
- The expert's AdaRMS norms use openpi's ``x + y * gate`` (no +1), i.e. ``gate_offset = 0``; the expert parts
  pi0.5 lacks (the goal/state/duration tokens, NGM's route) keep their initialization, the action tokens' type
  embedding is zeroed so they enter the expert as pi0.5's do.

Every check runs on shapes before any tensor is read (``CheckpointIndex.from_shapes`` for the full pi0.5 size
without weights), so nothing is copied unless everything fits.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from torch import nn

HF_VOCAB_PAD = 64  # HF's PaliGemma embedding has 257,216 rows for the 257,152-id tokenizer
PADDED_ACTION_DIM = 32  # openpi's / LeRobot's action_dim (max_action_dim) for pi0 and pi0.5
SIGLIP_HEAD_DIM = 72  # SigLIP So400m/14: 16 heads of 72 over 1152
FIX = ("build the model from the checkpoint's own shapes (wayvla_core.checkpoint.load_pi05_checkpoint, the "
       "policy spec DIR, or weights.pi05_config), which reads every width and depth from it")

_OPENPI = "paligemma_with_expert.paligemma."
_VIS = ("model.vision_tower.vision_model.", "model.vision_tower.")  # transformers 4 / 5 spellings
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
        (_OPENPI + "model.language_model.", tuple(_OPENPI + v for v in _VIS),
         _OPENPI + "model.multi_modal_projector.linear.", [_OPENPI + "lm_head.weight"]),
    ],
    "lerobot": [
        ("model." + _OPENPI + "model.language_model.", tuple("model." + _OPENPI + v for v in _VIS),
         "model." + _OPENPI + "model.multi_modal_projector.linear.", ["model." + _OPENPI + "lm_head.weight"]),
    ],
}
LAYOUTS = tuple(_PREFIXES)
EXPERT = "paligemma_with_expert.gemma_expert."  # under the layout's root ("" or "model.")
FLOW = ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out", "state_proj")
# ours (ActionExpert) <- theirs below the expert model / the root, by leading name
EXPERT_NAMES = {"blocks": "layers", "final_norm": "norm", "time_in": "time_mlp_in", "time_out": "time_mlp_out",
                "action_in": "action_in_proj", "action_out": "action_out_proj", "state_in": "state_proj"}
OPENPI_NAMES = {v: k for k, v in EXPERT_NAMES.items()}  # theirs -> ours


class CheckpointError(ValueError):
    """A checkpoint does not fit the model: names the key, the shapes and the fix."""


@dataclass
class LoadReport:
    layout: str
    files: list[str]
    loaded: int = 0  # tensors copied
    source_dtypes: set[str] = field(default_factory=set)
    notes: list[str] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)  # checkpoint keys the loaded part does not take
    kept_init: list[str] = field(default_factory=list)  # our keys the checkpoint has no counterpart for

    def lines(self) -> list[str]:
        return [f"{self.loaded} tensors from {', '.join(self.files)} ({self.layout} layout, "
                f"{'/'.join(sorted(self.source_dtypes)) or 'no'} tensors)", *self.notes]


class CheckpointIndex:
    """Key -> (file, shape, dtype) of one or more safetensors files; tensors are read on demand.

    ``from_shapes`` builds one from shapes alone (no file, no tensor): every check of a load runs on it, e.g.
    for the full pi0.5 size on a ``meta``-device model."""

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

    @classmethod
    def from_shapes(cls, shapes: dict[str, tuple[int, ...] | tuple[tuple[int, ...], Any]], name: str = "<shapes>"):
        """An index of shapes only: {key: shape} or {key: (shape, dtype)}; ``get`` refuses."""
        self = cls.__new__(cls)
        self.files = [name]
        self.meta = {}
        for k, v in shapes.items():
            shape, dtype = (v if len(v) == 2 and isinstance(v[0], tuple) else (v, "?"))
            self.meta[k] = ("", tuple(int(x) for x in shape), str(dtype).replace("torch.", ""))
        return self

    def __contains__(self, key: str) -> bool:
        return key in self.meta

    def shape(self, key: str) -> tuple[int, ...]:
        return self.meta[key][1]

    def get(self, key: str) -> torch.Tensor:
        f = self.meta[key][0]
        if not f:
            raise CheckpointError(f"{self.files[0]} holds shapes only; key {key!r} has no tensor to read")
        with safe_open(f, framework="pt") as h:
            return h.get_tensor(key)


_Checkpoint = CheckpointIndex  # the earlier name


def _index(source: str | Path | CheckpointIndex) -> CheckpointIndex:
    return source if isinstance(source, CheckpointIndex) else CheckpointIndex(source)


def _detect(ck: CheckpointIndex, layout: str) -> tuple[str, tuple[str, str, str, list[str]]]:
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


def detect_layout(source: str | Path | CheckpointIndex, layout: str = "auto") -> str:
    """The key layout of a checkpoint: ``hf_paligemma`` | ``openpi`` | ``lerobot``."""
    return _detect(_index(source), layout)[0]


def _root(layout: str) -> str:
    return "model." if layout == "lerobot" else ""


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


Plan = list[tuple[str, str, tuple[slice, ...] | None]]  # (ours, theirs, slices of theirs to take)


def plan_planner_load(model: nn.Module, source: str | Path | CheckpointIndex, layout: str = "auto"
                      ) -> tuple[Plan, LoadReport]:
    """Every planner parameter's checkpoint key and slice, checked on shapes alone (no tensor is read)."""
    ck = _index(source)
    name, prefixes = _detect(ck, layout)
    report = LoadReport(layout=name, files=ck.files)
    params = dict(model.named_parameters())
    plan: Plan = []
    for ours, theirs in planner_key_map(model, prefixes).items():
        want = tuple(params[ours].shape)
        if theirs not in ck and ours == "backbone.embed_tokens.weight":
            tied = [k for k in prefixes[3] if k in ck]
            if tied:
                report.notes.append(f"embedding read from the tied LM head {tied[0]!r}")
                theirs = tied[0]
        if theirs not in ck:
            raise CheckpointError(f"checkpoint ({name} layout) lacks key {theirs!r}, needed for {ours!r} of shape "
                                  f"{want}")
        have = ck.shape(theirs)
        rows = None
        if have != want and ours == "backbone.embed_tokens.weight" and have[1:] == want[1:] and have[0] > want[0]:
            if have[0] - want[0] != HF_VOCAB_PAD:
                raise CheckpointError(f"key {theirs!r} has shape {have}; the model expects {want} (vocabulary "
                                      f"{have[0]} != {want[0]})")
            rows = (slice(0, want[0]),)
            report.notes.append(f"dropped the {have[0] - want[0]} HF vocabulary padding rows of {theirs!r}")
        elif have != want:
            raise CheckpointError(f"key {theirs!r} has shape {have}; the model expects {want} for {ours!r}; fix: {FIX}")
        plan.append((ours, theirs, rows))
    used = {t for _, t, _ in plan}
    report.unused = sorted(k for k in ck.meta if k not in used and k not in prefixes[3])
    return plan, report


def _copy(params: dict[str, torch.Tensor], ck: CheckpointIndex, plan: Plan, report: LoadReport) -> None:
    with torch.no_grad():
        for ours, theirs, sl in plan:
            t = ck.get(theirs)
            report.source_dtypes.add(str(t.dtype).replace("torch.", ""))
            if sl is not None:
                t = t[sl]
            params[ours].copy_(t.to(params[ours].dtype))
            report.loaded += 1


def load_planner_weights(model: nn.Module, path: str | Path | CheckpointIndex, layout: str = "auto") -> LoadReport:
    """Copy a PaliGemma / pi0.5 checkpoint into ``model`` (a ``PlannerModel``), after checking every key and shape.

    Raises ``CheckpointError`` naming the key and both shapes on any mismatch, or the key on a missing one;
    nothing is copied unless everything fits.
    """
    ck = _index(path)
    plan, report = plan_planner_load(model, ck, layout)
    _copy(dict(model.named_parameters()), ck, plan, report)
    return report


# --- the action expert -------------------------------------------------------------------------------------------
def _expert_prefixes(ck: CheckpointIndex, layout: str) -> tuple[str, str, str]:
    """(layout name, expert model prefix, flow-projection root) of a pi0.5 checkpoint."""
    name, _ = _detect(ck, layout)
    if name == "hf_paligemma":
        raise CheckpointError("a PaliGemma checkpoint has no action expert; use an openpi or LeRobot pi0.5 checkpoint")
    root = _root(name)
    exp = root + EXPERT + "model."
    if not any(k.startswith(exp) for k in ck.meta):
        raise CheckpointError(f"checkpoint ({name} layout) has no keys under {exp!r}: not a pi0 / pi0.5 checkpoint")
    if exp + "layers.0.input_layernorm.weight" in ck and exp + "layers.0.input_layernorm.dense.weight" not in ck:
        raise CheckpointError(f"{exp}layers.0.input_layernorm.weight is a plain RMSNorm scale: this is a pi0 "
                              "checkpoint; the expert here is pi0.5's, with adaRMS norms "
                              f"({exp}layers.N.input_layernorm.dense.weight). Use a pi0.5 (pi05) checkpoint")
    return name, exp, root


def _theirs_for(ours: str, exp: str, root: str) -> str:
    head, _, rest = ours.partition(".")
    theirs = EXPERT_NAMES.get(head, head)
    return (exp if head in ("blocks", "final_norm") else root) + f"{theirs}.{rest}"


def padding_note(action_dim: int, padded: int, trained: int | None, source: str = "the checkpoint") -> str:
    """What the action-projection slicing keeps and drops, and whether the dropped part is openpi's padding."""
    a, p = action_dim, padded
    head = (f"action projections: kept action_in_proj's input columns 0..{a - 1} and action_out_proj's output rows "
            f"(and bias) 0..{a - 1} of {p}; dropped {a}..{p - 1}. openpi (PadStatesAndActions) and LeRobot "
            f"(pad_vector) append zeros to a robot's actions up to action_dim {p}, so a robot's dims come first")
    if trained is None:
        return head + f"; {source} does not record the action size it was trained on: the dropped dims are taken " \
                      "to be padding"
    if trained == a:
        return head + f"; {source} was trained on {trained}-dim actions: what is dropped is exactly that padding"
    if trained < a:
        return head + (f"; {source} was trained on {trained}-dim actions, so the kept dims {trained}..{a - 1} were "
                       "padding there and carry no trained meaning until fine-tuned")
    return head + (f"; {source} was trained on {trained}-dim actions: dims {a}..{trained - 1} are trained dims this "
                   "robot does not have, dropped beside the padding")


def plan_expert_load(expert: nn.Module, source: str | Path | CheckpointIndex, layout: str = "auto",
                     trained_action_dim: int | None = None, source_name: str = "the checkpoint"
                     ) -> tuple[Plan, LoadReport]:
    """Every pi0.5 expert tensor's counterpart in ``expert`` (an ``ActionExpert``) and slice, on shapes alone.

    The action projections are sliced to the robot's ``expert.action_dim`` (see the module docstring); any other
    mismatch raises ``CheckpointError`` naming the key, both shapes and the fix."""
    ck = _index(source)
    name, exp, root = _expert_prefixes(ck, layout)
    params = dict(expert.named_parameters())
    report = LoadReport(layout=name, files=ck.files)
    a = int(expert.action_dim)
    plan: Plan = []
    padded: set[int] = set()
    for ours, p in params.items():
        head = ours.split(".")[0]
        if head not in EXPERT_NAMES:
            continue  # ours only: goal / gripper / duration tokens, type embedding, NGM
        theirs = _theirs_for(ours, exp, root)
        want = tuple(p.shape)
        if theirs not in ck:
            if head == "state_in":
                continue  # pi0.5 has no state projection (the state is in the prefix); ours keeps its init
            raise CheckpointError(f"checkpoint ({name} layout) lacks key {theirs!r}, needed for expert.{ours} of "
                                  f"shape {want}")
        have = ck.shape(theirs)
        sl: tuple[slice, ...] | None = None
        # (which axis of the tensor is the action axis) for the projections openpi pads
        axis = {"action_in.weight": 1, "state_in.weight": 1, "action_out.weight": 0, "action_out.bias": 0}.get(ours)
        if axis is not None and len(have) == len(want) and have != want and \
                all(h == w for i, (h, w) in enumerate(zip(have, want, strict=True)) if i != axis):
            if have[axis] < a:
                raise CheckpointError(
                    f"key {theirs!r} has shape {have}: the checkpoint's action projections take {have[axis]} dims, "
                    f"the robot has {a} (expert.{ours} {want}); a robot of more than {have[axis]} action dims cannot "
                    "start from this checkpoint: pick a robot profile that fits, or train from scratch")
            padded.add(have[axis])
            sl = (slice(None), slice(0, a)) if axis == 1 else (slice(0, a),)
        elif have != want:
            raise CheckpointError(f"key {theirs!r} has shape {have}; ours expert.{ours} is {want}; fix: {FIX}")
        plan.append((ours, theirs, sl))
    if "action_in.weight" in params:
        p_in = ck.shape(_theirs_for("action_in.weight", exp, root))[1]
        p_out = ck.shape(_theirs_for("action_out.weight", exp, root))[0]
        if p_in != p_out:
            raise CheckpointError(f"{root}action_in_proj.weight takes {p_in} action dims but {root}action_out_proj."
                                  f"weight gives {p_out}: an inconsistent checkpoint (openpi pads both to 32)")
        if p_in > a or padded:
            report.notes.append(padding_note(a, p_in, trained_action_dim, source_name))
    if not any(o == "state_in.weight" for o, _, _ in plan) and root + "state_proj.weight" not in ck:
        report.notes.append("no state_proj (pi0.5 puts the state into the prefix): the expert's state token keeps "
                            "its initialization")
    used = {t for _, t, _ in plan}
    lm_head = root + EXPERT + "lm_head.weight"
    if lm_head in ck:
        report.notes.append(f"not loaded: {lm_head} {ck.shape(lm_head)}, the expert's LM head, which pi0.5 never "
                            "uses (its embed_tokens is None)")
    report.unused = sorted(k for k in ck.meta if k not in used and (k.startswith(root + EXPERT) or
                                                                    k[len(root):].split(".")[0] in FLOW))
    report.kept_init = sorted(k for k in expert.state_dict() if k not in {o for o, _, _ in plan})
    return plan, report


def _to_openpi_gates(expert: nn.Module) -> None:
    """openpi's AdaRMS residual ``x + y·gate`` (gate offset 0), and action tokens without our type embedding."""
    with torch.no_grad():
        expert.gate_offset.fill_(0.0)
        if hasattr(expert, "type_embed"):
            expert.type_embed[-1].zero_()  # the action tokens' row: they enter as pi0.5's do
    expert._apply_gate_offset()


def load_expert_weights(expert: nn.Module, path: str | Path | CheckpointIndex, layout: str = "auto",
                        trained_action_dim: int | None = None, source_name: str = "the checkpoint") -> LoadReport:
    """Copy a pi0.5 checkpoint's action expert into ``expert`` (an ``ActionExpert`` of the robot's action size),
    slicing openpi's 32-dim padded action projections to the robot's dims; nothing is copied unless all fits."""
    ck = _index(path)
    plan, report = plan_expert_load(expert, ck, layout, trained_action_dim, source_name)
    _copy(dict(expert.named_parameters()), ck, plan, report)
    _to_openpi_gates(expert)
    report.notes.append("AdaRMS gates switched to openpi's x + y·gate (gate_offset 0); the action tokens' type "
                        "embedding zeroed; kept at init (no pi0.5 counterpart): "
                        + ", ".join(sorted({k.split(".")[0] for k in report.kept_init if k != "gate_offset"})))
    return report


def copy_expert_tensors(expert: nn.Module, tensors: dict[str, torch.Tensor]) -> LoadReport:
    """``load_expert_weights`` for tensors already read (``expert_tensors``: names below the expert model, the flow
    projections under their own names)."""
    own = set(dict(expert.named_parameters()))
    shapes: dict[str, tuple[int, ...]] = {}
    for k, v in tensors.items():
        head = k.split(".")[0]
        ours = f"{OPENPI_NAMES.get(head, head)}.{k.partition('.')[2]}"
        if ours not in own:
            raise CheckpointError(f"openpi expert tensor {k!r} has no counterpart ({ours!r}) in this expert")
        shapes[(k if head in FLOW else EXPERT + "model." + k)] = tuple(v.shape)
    shapes.setdefault(_OPENPI + "model.language_model.layers.0.self_attn.q_proj.weight", (1, 1))  # the layout mark
    ck = CheckpointIndex.from_shapes(shapes, name="<tensors>")
    plan, report = plan_expert_load(expert, ck, "openpi")
    params = dict(expert.named_parameters())
    with torch.no_grad():
        for ours, theirs, sl in plan:
            t = tensors[theirs[len(EXPERT + "model."):] if theirs.startswith(EXPERT) else theirs]
            report.source_dtypes.add(str(t.dtype).replace("torch.", ""))
            params[ours].copy_((t if sl is None else t[sl]).to(params[ours].dtype))
            report.loaded += 1
    _to_openpi_gates(expert)
    return report


def expert_tensors(path: str | Path, layout: str = "auto") -> dict[str, torch.Tensor]:
    """The pi0.5 action expert's tensors (openpi / LeRobot layouts), keyed below ``gemma_expert.model.``
    (e.g. ``layers.0.input_layernorm.dense.weight``), plus the flow projections (``action_in_proj.weight``,
    ``time_mlp_in.weight``, ...) under their own names."""
    ck = CheckpointIndex(path)
    name, _ = _detect(ck, layout)
    if name == "hf_paligemma":
        raise CheckpointError("a PaliGemma checkpoint has no action expert; use an openpi or LeRobot pi0.5 checkpoint")
    root = _root(name)
    exp = root + EXPERT + "model."
    out = {k[len(exp) :]: ck.get(k) for k in ck.meta if k.startswith(exp)}
    for k in ck.meta:
        rest = k[len(root) :] if k.startswith(root) else None
        if rest and rest.split(".")[0] in FLOW:
            out[rest] = ck.get(k)
    if not out:
        raise CheckpointError(f"checkpoint ({name} layout) has no keys under {exp!r}")
    return out


# --- the architecture a pi0.5 checkpoint holds ------------------------------------------------------------------
@dataclass(frozen=True)
class Pi05Arch:
    """What a pi0.5 checkpoint's shapes say about its model (``pi05_arch``)."""

    layout: str
    vision: Any  # VisionConfig
    backbone: Any  # GemmaConfig
    expert: Any  # GemmaConfig
    action_dim: int  # the padded action size of the flow projections (32)
    state_proj: bool  # a pi0-style state projection is present


def _layers(ck: CheckpointIndex, prefix: str, probe: str) -> int:
    pat = re.compile(re.escape(prefix) + r"(\d+)\." + re.escape(probe) + "$")
    found = sorted({int(m.group(1)) for k in ck.meta if (m := pat.match(k))})
    if not found or found != list(range(len(found))):
        raise CheckpointError(f"no consecutive layers {prefix}N.{probe} in the checkpoint (found {found[:5]}...)")
    return len(found)


def _gemma_arch(ck: CheckpointIndex, prefix: str, vocab: int):
    from wayvla_core.models.gemma import GemmaConfig

    depth = _layers(ck, prefix + "layers.", "self_attn.q_proj.weight")
    q, k = ck.shape(prefix + "layers.0.self_attn.q_proj.weight"), ck.shape(prefix + "layers.0.self_attn.k_proj.weight")
    head_dim = k[0]  # Gemma 2B and the 300M expert are multi-query: one K/V head
    if q[0] % head_dim:
        raise CheckpointError(f"{prefix}layers.0.self_attn.q_proj.weight {q} is not a whole number of the "
                              f"{head_dim}-wide heads of k_proj {k} (Gemma 2B / 300M have one K/V head)")
    mlp = ck.shape(prefix + "layers.0.mlp.gate_proj.weight")[0]
    return GemmaConfig(q[1], depth, mlp, q[0] // head_dim, 1, head_dim, vocab)


def pi05_arch(source: str | Path | CheckpointIndex, layout: str = "auto") -> Pi05Arch:
    """The vision tower, backbone and expert configs a pi0.5 checkpoint's shapes spell (no tensor is read).

    Shapes give every width, depth and MLP size; the head layout follows the architecture: Gemma's one K/V head
    (head_dim = k_proj rows) and SigLIP So400m's 72-wide heads."""
    from wayvla_core.models.configs import VisionConfig

    ck = _index(source)
    name, (lm, vis, _, heads) = _detect(ck, layout)
    _, exp, root = _expert_prefixes(ck, name)
    emb = lm + "embed_tokens.weight"
    emb = emb if emb in ck else next((h for h in heads if h in ck), emb)
    if emb not in ck:
        raise CheckpointError(f"checkpoint ({name} layout) has neither {lm}embed_tokens.weight nor {heads[0]!r}")
    vocab = ck.shape(emb)[0]
    backbone = _gemma_arch(ck, lm, vocab)
    expert = _gemma_arch(ck, exp, vocab)
    pe = ck.shape(vis + "embeddings.patch_embedding.weight")  # [width, 3, patch, patch]
    n_pos = ck.shape(vis + "embeddings.position_embedding.weight")[0]
    grid = round(n_pos**0.5)
    if grid * grid != n_pos:
        raise CheckpointError(f"{vis}embeddings.position_embedding.weight has {n_pos} rows, not a square patch grid")
    if pe[0] % SIGLIP_HEAD_DIM:
        raise CheckpointError(f"{vis}embeddings.patch_embedding.weight {pe}: vision width {pe[0]} is not a multiple "
                              f"of SigLIP So400m's {SIGLIP_HEAD_DIM}-wide heads; not a PaliGemma vision tower")
    vdepth = _layers(ck, vis + "encoder.layers.", "self_attn.q_proj.weight")
    vmlp = ck.shape(vis + "encoder.layers.0.mlp.fc1.weight")[0]
    vision = VisionConfig(grid * pe[2], pe[2], pe[0], vdepth, pe[0] // SIGLIP_HEAD_DIM, vmlp)
    a_in = root + "action_in_proj.weight"
    if a_in not in ck:
        raise CheckpointError(f"checkpoint ({name} layout) lacks {a_in!r}: not a pi0.5 checkpoint")
    return Pi05Arch(name, vision, backbone, expert, ck.shape(a_in)[1], root + "state_proj.weight" in ck)


def pi05_config(source: str | Path | CheckpointIndex, profile: str, layout: str = "auto",
                cameras: tuple[str, ...] | None = None, conditioning: str = "ngm", max_text_len: int = 200):
    """The WayvlaConfig of a pi0.5 checkpoint for a robot profile (see ``configs.pi05_like``)."""
    from wayvla_core.models.configs import pi05_like

    arch = pi05_arch(source, layout)
    return pi05_like(profile, arch.vision, arch.backbone, arch.expert, cameras=cameras, conditioning=conditioning,
                     max_text_len=max_text_len)
