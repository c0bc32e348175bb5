"""Checkpoint loading: tiny files in the exact HF PaliGemma / openpi / LeRobot pi0.5 key layouts; pi05 size."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from wayvla_core.models.configs import get_config
from wayvla_core.models.gemma import Block
from wayvla_core.models.planner import PlannerModel, num_params
from wayvla_core.models.weights import CheckpointError, expert_tensors, load_planner_weights
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer
from wayvla_core.types import Observation

# Names written out as the sources spell them (HF transformers PaliGemma/SigLIP/Gemma, openpi's converter).
LM = {
    "hf_old": "language_model.model.",
    "hf_new": "model.language_model.",
    "openpi": "paligemma_with_expert.paligemma.model.language_model.",
    "lerobot": "model.paligemma_with_expert.paligemma.model.language_model.",
}
VIS = {
    "hf_old": "vision_tower.vision_model.",
    "hf_new": "model.vision_tower.vision_model.",
    "openpi": "paligemma_with_expert.paligemma.model.vision_tower.vision_model.",
    "lerobot": "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.",
}
PROJ = {
    "hf_old": "multi_modal_projector.linear.",
    "hf_new": "model.multi_modal_projector.linear.",
    "openpi": "paligemma_with_expert.paligemma.model.multi_modal_projector.linear.",
    "lerobot": "model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.",
}


def tiny_model(seed: int) -> PlannerModel:
    cfg = get_config("tiny", "libero")
    p = get_profile("libero")
    torch.manual_seed(seed)
    return PlannerModel(cfg, WaypointTokenizer(p, NormStats(-np.ones(6), np.ones(6)), cfg.backbone.vocab_size)).eval()


def source_state(m: PlannerModel, layout: str) -> dict[str, torch.Tensor]:
    """The tiny model's weights under the source's names (written from the naming scheme, not from our loader)."""
    lm, vis, proj = LM[layout], VIS[layout], PROJ[layout]
    v, b = m.vision.vision_model, m.backbone
    sd = {
        vis + "embeddings.patch_embedding.weight": v.embeddings.patch_embedding.weight,
        vis + "embeddings.patch_embedding.bias": v.embeddings.patch_embedding.bias,
        vis + "embeddings.position_embedding.weight": v.embeddings.position_embedding.weight,
        vis + "post_layernorm.weight": v.post_layernorm.weight,
        vis + "post_layernorm.bias": v.post_layernorm.bias,
        proj + "weight": m.vision.projector.weight,
        proj + "bias": m.vision.projector.bias,
        lm + "embed_tokens.weight": b.embed_tokens.weight,
        lm + "norm.weight": b.norm.weight,
    }
    for i, layer in enumerate(v.encoder.layers):
        for n in ("layer_norm1", "layer_norm2", "self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj",
                  "self_attn.out_proj", "mlp.fc1", "mlp.fc2"):
            mod = layer.get_submodule(n)
            sd[f"{vis}encoder.layers.{i}.{n}.weight"] = mod.weight
            sd[f"{vis}encoder.layers.{i}.{n}.bias"] = mod.bias
    for i, layer in enumerate(b.layers):
        for n in ("input_layernorm", "post_attention_layernorm", "self_attn.q_proj", "self_attn.k_proj",
                  "self_attn.v_proj", "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj"):
            sd[f"{lm}layers.{i}.{n}.weight"] = layer.get_submodule(n).weight
    return {k: t.detach().clone().contiguous() for k, t in sd.items()}


def prefix_out(m: PlannerModel) -> torch.Tensor:
    rng = np.random.default_rng(0)
    o = Observation({c: rng.integers(0, 256, (30, 30, 3), dtype=np.uint8) for c in m.cfg.cameras},
                    np.zeros(7), "lift the bowl")
    with torch.no_grad():
        return torch.cat([kv[0] for kv in m.prefill(m.prepare([o])).kv], 1)


@pytest.mark.parametrize("layout", ["hf_old", "hf_new", "openpi", "lerobot"])
def test_load_each_layout_reproduces_the_source_model(tmp_path, layout):
    src, dst = tiny_model(0), tiny_model(1)
    sd = source_state(src, layout)
    if layout in ("openpi", "lerobot"):  # tied pair saved under the LM head name only, plus expert keys
        root = "model." if layout == "lerobot" else ""
        sd[root + "paligemma_with_expert.paligemma.lm_head.weight"] = sd.pop(LM[layout] + "embed_tokens.weight")
        sd[root + "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.weight"] = torch.ones(3, 2)
        sd[root + "action_in_proj.weight"] = torch.ones(4, 5)
    save_file(sd, str(tmp_path / "model.safetensors"))
    assert not torch.allclose(prefix_out(src), prefix_out(dst))
    rep = load_planner_weights(dst, tmp_path)
    assert rep.layout == {"hf_old": "hf_paligemma", "hf_new": "hf_paligemma"}.get(layout, layout)
    assert rep.loaded == sum(1 for n, _ in dst.named_parameters() if not n.startswith("first_query"))
    assert torch.allclose(prefix_out(src), prefix_out(dst), atol=1e-6)
    if layout in ("openpi", "lerobot"):
        assert any("tied LM head" in n for n in rep.notes)
        ex = expert_tensors(tmp_path)
        assert set(ex) == {"layers.0.input_layernorm.dense.weight", "action_in_proj.weight"}
        assert any("gemma_expert" in k for k in rep.unused)


def test_bfloat16_checkpoint_is_cast_to_the_model_dtype(tmp_path):
    src, dst = tiny_model(0), tiny_model(1)
    sd = {k: t.to(torch.bfloat16) for k, t in source_state(src, "openpi").items()}
    save_file(sd, str(tmp_path / "w.safetensors"))
    rep = load_planner_weights(dst, tmp_path / "w.safetensors", layout="openpi")
    assert rep.source_dtypes == {"bfloat16"}
    w = dst.backbone.layers[0].self_attn.q_proj.weight
    assert w.dtype == torch.float32
    assert torch.equal(w, src.backbone.layers[0].self_attn.q_proj.weight.to(torch.bfloat16).float())


def test_hf_padded_vocabulary_rows_are_dropped(tmp_path):
    """HF stores PaliGemma's embedding with 64 padding rows (257,216 for 257,152 ids); they are dropped."""
    src = tiny_model(0)
    sd = source_state(src, "hf_new")
    emb = sd["model.language_model.embed_tokens.weight"]
    sd["model.language_model.embed_tokens.weight"] = torch.cat([emb, torch.randn(64, emb.shape[1])])
    save_file(sd, str(tmp_path / "model.safetensors"))
    dst = tiny_model(1)
    rep = load_planner_weights(dst, tmp_path)
    assert any("64 HF vocabulary padding rows" in n for n in rep.notes)
    assert torch.equal(dst.backbone.embed_tokens.weight, emb)
    sd["model.language_model.embed_tokens.weight"] = torch.cat([emb, torch.zeros(7, emb.shape[1])])
    save_file(sd, str(tmp_path / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"embed_tokens.weight' has shape \(605, 64\).*\(598, 64\)"):
        load_planner_weights(tiny_model(1), tmp_path)  # 7 extra rows is not HF's padding: refused


def test_mismatched_and_missing_keys_are_named(tmp_path):
    src = tiny_model(0)
    sd = source_state(src, "openpi")
    k = "paligemma_with_expert.paligemma.model.language_model.layers.1.mlp.up_proj.weight"
    sd[k] = torch.zeros(5, 64)
    save_file(sd, str(tmp_path / "bad.safetensors"))
    dst = tiny_model(1)
    before = dst.backbone.layers[0].self_attn.q_proj.weight.clone()
    with pytest.raises(CheckpointError, match=r"layers\.1\.mlp\.up_proj\.weight' has shape \(5, 64\); the model "
                                              r"expects \(128, 64\)"):
        load_planner_weights(dst, tmp_path / "bad.safetensors")
    assert torch.equal(dst.backbone.layers[0].self_attn.q_proj.weight, before)  # nothing copied
    sd = source_state(src, "hf_old")
    del sd["vision_tower.vision_model.encoder.layers.0.mlp.fc2.bias"]
    save_file(sd, str(tmp_path / "missing.safetensors"))
    with pytest.raises(CheckpointError, match=r"lacks key 'vision_tower.vision_model.encoder.layers.0.mlp.fc2.bias'"
                                              r".*shape \(32,\)"):
        load_planner_weights(dst, tmp_path / "missing.safetensors")
    save_file({"foo.weight": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="matches none of the layouts"):
        load_planner_weights(dst, tmp_path / "other.safetensors")
    with pytest.raises(FileNotFoundError):
        load_planner_weights(dst, tmp_path / "nope")


def test_pi05_parameter_count_on_meta_device():
    cfg = get_config("pi05", "dual_arm")
    p = get_profile("dual_arm")
    tok = WaypointTokenizer(p, NormStats(-np.ones(14), np.ones(14)), cfg.backbone.vocab_size)
    with torch.device("meta"):
        m = PlannerModel(cfg, tok, text_tokenizer=object())
        expert = torch.nn.ModuleList(Block(cfg.expert, cond_dim=cfg.expert.width) for _ in range(cfg.expert.depth))
    vision = num_params(m.vision)
    lm = num_params(m.backbone)
    assert m.backbone.embed_tokens.weight.is_meta
    assert lm - 257152 * 2048 == 1_981_884_416  # Gemma-2B without its embedding table
    assert 0.40e9 < vision < 0.43e9  # SigLIP So400m/14 + projector
    assert 2.88e9 < vision + lm < 2.94e9  # PaliGemma 3B, "about 2.9B"
    assert 0.30e9 < num_params(expert) < 0.45e9  # Gemma-300M layers (+ AdaRMS modulation)
    assert cfg.vision.num_tokens == 256


def test_matches_hf_transformers_paligemma_numerically(tmp_path):
    """A tiny HF PaliGemma (random weights), saved by save_pretrained, loads into ours and computes the same
    image tokens, hidden states and logits: key names, RoPE layout, norms, GeGLU, MQA and scaling all agree."""
    transformers = pytest.importorskip("transformers", reason="HF reference implementation (installed with peft)")
    hcfg = transformers.PaliGemmaConfig(
        text_config=dict(model_type="gemma", hidden_size=64, num_hidden_layers=2, intermediate_size=128,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=32, vocab_size=598),
        vision_config=dict(model_type="siglip_vision_model", hidden_size=32, num_hidden_layers=1,
                           num_attention_heads=2, intermediate_size=64, image_size=28, patch_size=14,
                           projection_dim=64),
        projection_dim=64, vocab_size=598, image_token_id=597)
    torch.manual_seed(0)
    hf = transformers.PaliGemmaForConditionalGeneration(hcfg).eval()
    with torch.no_grad():
        for p in hf.parameters():  # HF zero-inits norms; random values make every weight matter
            p.normal_(0.0, 0.2)
    hf.save_pretrained(tmp_path)
    ours = tiny_model(1)
    rep = load_planner_weights(ours, tmp_path)
    assert rep.layout == "hf_paligemma"
    with torch.no_grad():
        px = torch.randn(2, 3, 28, 28)
        hf_img = hf.model.get_image_features(px)
        hf_img = getattr(hf_img, "pooler_output", hf_img)
        assert torch.allclose(ours.vision(px), hf_img, atol=1e-5)
        ids = torch.randint(0, 598, (1, 9))
        from wayvla_core.models.masks import make_attn_mask

        pos, flags = torch.arange(9)[None], torch.zeros(1, 9, dtype=torch.bool)
        # HF's PaliGemma text model attends bidirectionally without token_type_ids: our prefix layout
        h_hf = hf.model.language_model(input_ids=ids).last_hidden_state
        h, _ = ours.backbone(ours.backbone.embed(ids), pos, make_attn_mask(flags, flags))
        assert torch.allclose(h, h_hf, atol=1e-4), (h - h_hf).abs().max()
        assert torch.allclose(ours.backbone.logits(h), hf.lm_head(h_hf), atol=1e-3)
        text_cfg = {**hf.config.text_config.to_dict(), "use_bidirectional_attention": False}
        causal_cfg = transformers.GemmaConfig(**text_cfg)
        causal = transformers.GemmaModel(causal_cfg).eval()  # the same weights, causal: our Token-AR layout
        causal.load_state_dict(hf.model.language_model.state_dict())
        h_hf = causal(input_ids=ids).last_hidden_state
        h, _ = ours.backbone(ours.backbone.embed(ids), pos, make_attn_mask(~flags, flags))
        assert torch.allclose(h, h_hf, atol=1e-4), (h - h_hf).abs().max()
