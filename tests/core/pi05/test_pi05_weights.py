"""pi0.5 checkpoints (openpi's PyTorch export, LeRobot's pi05 policy) into planner and expert: the fixtures have the
real key sets, dtypes and non-width dimensions; the padded action projections are sliced to the robot's dims; every
other mismatch names the key, both shapes and the fix; the full pi0.5 size is checked on shapes alone."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

from tests.support import pi05_fixtures as fx
from wayvla_core.checkpoint import CheckpointError, load_pi05_checkpoint
from wayvla_core.models import weights as W
from wayvla_core.models.configs import get_config, pi05_like
from wayvla_core.models.expert import ActionExpert, load_openpi_expert
from wayvla_core.models.gemma import GemmaConfig
from wayvla_core.models.vla import WayvlaModel
from wayvla_core.policy import Executor, Planner
from wayvla_core.profiles import get_profile
from wayvla_core.types import Observation

DUAL = get_profile("dual_arm")


def tensor(path: Path, key: str) -> torch.Tensor:
    with safe_open(str(path / "model.safetensors"), framework="pt") as h:
        return h.get_tensor(key)


def observation(model: WayvlaModel, seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    state = np.concatenate([rng.uniform(-0.3, 0.3, DUAL.n_config), [0.085, 0.0]])
    return Observation({c: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for c in model.cfg.cameras}, state,
                       "put the pepper in the box")


def test_fixtures_have_the_exports_key_sets_dtypes_and_dimensions(openpi_dir: Path, lerobot_dir: Path):
    with safe_open(str(openpi_dir / "model.safetensors"), framework="pt") as h:
        o = {k: (tuple(h.get_slice(k).get_shape()), h.get_slice(k).get_dtype()) for k in h.keys()}
        o_meta = h.metadata()
    with safe_open(str(lerobot_dir / "model.safetensors"), framework="pt") as h:
        lr = {k: (tuple(h.get_slice(k).get_shape()), h.get_slice(k).get_dtype()) for k in h.keys()}
    assert {"model." + k for k in o} == set(lr)  # LeRobot: openpi's module under ``model.``
    assert {dt for _, dt in o.values()} == {"BF16"}  # openpi's converter: model.to(bfloat16)
    assert lr["model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight"][1] == "F32"
    assert lr["model.action_in_proj.weight"][1] == "F32" and lr["model.paligemma_with_expert.paligemma.lm_head." \
                                                                "weight"][1] == "BF16"
    # the 257,152-row embedding (tied: saved as the LM head, save_model's metadata names the dropped twin) ...
    assert o["paligemma_with_expert.paligemma.lm_head.weight"][0] == (257152, 8)
    assert "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight" not in o
    assert o_meta["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"] == \
        "paligemma_with_expert.paligemma.lm_head.weight"
    assert o["paligemma_with_expert.gemma_expert.lm_head.weight"][0] == (257152, 4)  # ... and the expert's unused one
    assert o["action_in_proj.weight"][0] == (4, 32) and o["action_out_proj.weight"][0] == (32, 4)  # action_dim 32
    assert not any("state_proj" in k for k in o)  # pi0.5: the state is in the prompt
    assert o["paligemma_with_expert.gemma_expert.model.layers.1.input_layernorm.dense.weight"][0] == (12, 4)
    assert o["paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.position_embedding."
             "weight"][0] == (256, 72)  # 224 px / 14 px patches
    for d in (openpi_dir, lerobot_dir):
        assert (d / "model.safetensors").stat().st_size < 8e6  # a few MB each
    full = fx.key_shapes("openpi", fx.FULL)
    per_layer = lambda keys: {re.sub(r"layers\.\d+\.", "layers.N.", k) for k in keys}  # noqa: E731
    assert per_layer(full) == per_layer(o) and len(full) == len(o) + 16 * 9 + 26 * 16 + 16 * 11 == 812  # deeper
    assert full["paligemma_with_expert.paligemma.model.language_model.layers.17.mlp.gate_proj.weight"][0] == (16384,
                                                                                                           2048)
    n = sum(int(np.prod(s)) for s, _ in full.values())
    assert 3.6e9 < n < 3.75e9, n  # PaliGemma 3B + the 300M expert + its unused 257,152 x 1024 head


@pytest.mark.parametrize("kind", ["openpi", "lerobot"])
def test_planner_and_expert_load_and_run(kind: str, openpi_dir: Path, lerobot_dir: Path):
    d = openpi_dir if kind == "openpi" else lerobot_dir
    root = "model." if kind == "lerobot" else ""
    m = load_pi05_checkpoint(d, "dual_arm")
    assert m.cfg.name == "pi05-reduced" and m.cfg.backbone.vocab_size == 257152
    assert (m.cfg.backbone.width, m.cfg.expert.width, m.cfg.vision.width, m.cfg.backbone.head_dim) == (8, 4, 72, 256)
    assert m.cfg.cameras == ("external", "left_wrist", "right_wrist") and m.cfg.vision.num_tokens == 256
    P = root + "paligemma_with_expert."
    emb = tensor(d, P + "paligemma.lm_head.weight")
    assert torch.equal(m.planner.backbone.embed_tokens.weight, emb.float())
    q = tensor(d, P + "paligemma.model.language_model.layers.1.self_attn.q_proj.weight")
    assert torch.equal(m.planner.backbone.layers[1].self_attn.q_proj.weight, q.float())
    dense = tensor(d, P + "gemma_expert.model.layers.0.input_layernorm.dense.weight")
    assert torch.equal(m.expert.blocks[0].input_layernorm.dense.weight, dense.float())
    # the padded action projections: the robot's first 16 of 32
    a_in, a_out = tensor(d, root + "action_in_proj.weight"), tensor(d, root + "action_out_proj.weight")
    assert torch.equal(m.expert.action_in.weight, a_in[:, :16].float())
    assert torch.equal(m.expert.action_out.weight, a_out[:16].float())
    assert torch.equal(m.expert.action_out.bias, tensor(d, root + "action_out_proj.bias")[:16].float())
    assert torch.equal(m.expert.action_in.bias, tensor(d, root + "action_in_proj.bias").float())
    assert float(m.expert.gate_offset) == 0.0 and m.expert.blocks[1].post_attention_layernorm.gate_offset == 0.0
    assert torch.count_nonzero(m.expert.type_embed[-1]) == 0
    report = "\n".join(m.load_report)
    assert "dropped 16..31" in report and "exactly that padding" in report, report
    assert "expert's LM head" in report and "257152" in report
    # a forward pass: a plan from the planner, an action chunk from the expert on the planner's prefill
    planner = Planner(m)
    executor = Executor.sharing(planner)
    obs = observation(m)
    plan = planner.plan(obs)
    assert 1 <= len(plan.waypoints) + plan.ends <= DUAL.max_blocks and plan.backbone_passes <= 8
    wp = plan.waypoints[0] if plan.waypoints else None
    if wp is not None:
        out = executor.actions(obs, None, obs.state, wp, prefix=planner.last_prefix)
        acts = np.asarray(getattr(out, "actions", out))
        assert acts.shape[-1] == 16 and np.all(np.isfinite(acts))
    batch_ids = m.planner.text_tokenizer.encode(obs.instruction)[0]
    assert batch_ids[0] == 2 and batch_ids.max() < 256814  # <bos>, and no id in the 338 waypoint ids


def test_the_training_losses_run_with_gradients_on_the_fixture(openpi_dir: Path):
    m = load_pi05_checkpoint(openpi_dir, "dual_arm").train()
    x = m.planner.prepare([observation(m, 1), observation(m, 2)])
    cache = m.planner.prefill(x)
    s = torch.zeros(2, 16)
    fm = m.expert.fm_loss(cache.kv, cache.pad, torch.zeros(2, m.cfg.action_horizon, 16),
                          torch.ones(2, m.cfg.action_horizon, dtype=torch.bool), s, s[:, :14],
                          torch.zeros(2, 2, dtype=torch.long), torch.full((2,), 8))
    fm.backward()
    assert torch.isfinite(fm) and m.expert.action_in.weight.grad is not None
    assert m.planner.backbone.layers[0].self_attn.k_proj.weight.grad is not None  # the expert reads the backbone's K/V


def test_lerobot_variants_load(tmp_path: Path):
    # LeRobot's hub base keeps openpi's key names; a transformers-5 save spells the tower without vision_model.
    base = fx.write_lerobot_dir(tmp_path / "base", keys="openpi", seed=3)
    m = load_pi05_checkpoint(base, "dual_arm")
    assert "lerobot directory, openpi keys" in m.load_report[0]
    t5 = fx.write_lerobot_dir(tmp_path / "t5", vision_model=False, precision="float32", seed=4)
    m = load_pi05_checkpoint(t5, "dual_arm")
    w = tensor(t5, "model.paligemma_with_expert.paligemma.model.vision_tower.encoder.layers.0.mlp.fc1.weight")
    assert torch.equal(m.planner.vision.vision_model.encoder.layers[0].mlp.fc1.weight, w)
    assert "planner: copied 43 tensors (F32)" in m.load_report


def test_a_state_projection_loads_into_the_state_token_with_its_padding_dropped(tmp_path: Path):
    d = fx.write_openpi_dir(tmp_path / "sp", state_proj=True, seed=5)
    m = load_pi05_checkpoint(d, "dual_arm")
    assert torch.equal(m.expert.state_in.weight, tensor(d, "state_proj.weight")[:, :16].float())
    kept = next(line for line in m.load_report if "kept at init" in line)
    assert "state_in" not in kept and "ngm" in kept  # no longer among the parts kept at init


def test_another_robot_keeps_its_own_first_dims(openpi_dir: Path, lerobot_dir: Path):
    """libero (7 dims) from a checkpoint trained on 16-dim actions: the weights slice to 7 and the report says
    which trained dims go; the statistics of 16 dims cannot normalize 7 (next test file)."""
    cfg = W.pi05_config(lerobot_dir, "libero")
    e = ActionExpert(cfg.expert, 6, 1, 32, "ngm")
    rep = W.load_expert_weights(e, lerobot_dir, trained_action_dim=16, source_name="lerobot fixture")
    assert torch.equal(e.action_in.weight, tensor(lerobot_dir, "model.action_in_proj.weight")[:, :7].float())
    assert any("dims 7..15 are trained dims this robot does not have" in n for n in rep.notes), rep.notes
    rep = W.load_expert_weights(ActionExpert(cfg.expert, 14, 2, 32), openpi_dir, trained_action_dim=14)
    assert any("kept dims 14..15 were padding there" in n for n in rep.notes), rep.notes


def test_expert_mismatches_name_the_key_both_shapes_and_the_fix(openpi_dir: Path, tmp_path: Path):
    cfg = W.pi05_config(openpi_dir, "dual_arm")
    wide = GemmaConfig(8, cfg.expert.depth, cfg.expert.mlp_dim, 1, 1, 256, 257152)
    with pytest.raises(W.CheckpointError, match=r"key 'time_mlp_in\.weight' has shape \(4, 4\); ours expert\.time_in"
                                                r"\.weight is \(8, 8\); fix: build the model from the checkpoint's "
                                                r"own shapes"):
        W.load_expert_weights(ActionExpert(wide, 14, 2), openpi_dir)
    big = ActionExpert(cfg.expert, 38, 2)  # 40 action dims: more than openpi's 32
    before = big.time_in.weight.clone()
    with pytest.raises(W.CheckpointError, match=r"'action_in_proj\.weight' has shape \(4, 32\).*take 32 dims, the "
                                                r"robot has 40"):
        W.load_expert_weights(big, openpi_dir)
    assert torch.equal(big.time_in.weight, before)  # nothing copied
    # a pi0 checkpoint (plain RMSNorm expert) is named as such
    shapes = {k: v for k, v in fx.key_shapes("openpi").items() if ".dense." not in k}
    shapes |= {k.replace("input_layernorm.dense.weight", "input_layernorm.weight"): ((4,), torch.bfloat16)
               for k in fx.key_shapes("openpi") if k.endswith("input_layernorm.dense.weight")}
    with pytest.raises(W.CheckpointError, match="this is a pi0 checkpoint"):
        W.plan_expert_load(ActionExpert(cfg.expert, 14, 2), W.CheckpointIndex.from_shapes(shapes))
    # inconsistent padding of the two projections, a missing key
    shapes = fx.key_shapes("openpi") | {"action_out_proj.weight": ((24, 4), torch.bfloat16),
                                        "action_out_proj.bias": ((24,), torch.bfloat16)}
    with pytest.raises(W.CheckpointError, match="takes 32 action dims but action_out_proj.weight gives 24"):
        W.plan_expert_load(ActionExpert(cfg.expert, 14, 2), W.CheckpointIndex.from_shapes(shapes))
    shapes = {k: v for k, v in fx.key_shapes("openpi").items() if k != "time_mlp_out.bias"}
    with pytest.raises(W.CheckpointError, match=r"lacks key 'time_mlp_out\.bias', needed for expert\.time_out\.bias"):
        W.plan_expert_load(ActionExpert(cfg.expert, 14, 2), W.CheckpointIndex.from_shapes(shapes))


def test_planner_mismatch_names_the_fix(openpi_dir: Path):
    cfg = W.pi05_config(openpi_dir, "dual_arm")
    other = pi05_like("dual_arm", cfg.vision, GemmaConfig(8, 2, 24, 1, 1, 256, 257152), cfg.expert)
    m = WayvlaModel(other, text_tokenizer=object())
    with pytest.raises(W.CheckpointError, match=r"layers\.0\.mlp\.gate_proj\.weight' has shape \(16, 8\); the model "
                                                r"expects \(24, 8\).*fix: build the model from the checkpoint's own"):
        W.load_planner_weights(m.planner, openpi_dir)


def test_config_json_disagreeing_with_the_weights_is_named(tmp_path: Path):
    import json

    d = fx.write_openpi_dir(tmp_path / "bad", seed=6)
    cfg = json.loads((d / "config.json").read_text())
    (d / "config.json").write_text(json.dumps({**cfg, "action_dim": 24}))
    with pytest.raises(CheckpointError, match=r"padded to 24 but action_in_proj\.weight \(4, 32\) takes 32"):
        load_pi05_checkpoint(d, "dual_arm")


def test_load_openpi_expert_takes_tensors_of_the_padded_export(openpi_dir: Path):
    cfg = W.pi05_config(openpi_dir, "dual_arm")
    e = ActionExpert(cfg.expert, 14, 2, conditioning="ngm")
    rest = load_openpi_expert(e, W.expert_tensors(openpi_dir))
    assert "state_in.weight" in rest and any(k.startswith("ngm.") for k in rest)
    assert torch.equal(e.action_out.bias, tensor(openpi_dir, "action_out_proj.bias")[:16].float())


def test_full_pi05_shapes_map_onto_the_pi05_config_on_the_meta_device():
    """The real sizes, without allocating a weight: the shapes spell exactly the pi05 config, and every planner and
    expert parameter of a meta-device model finds its key (the action projections sliced 32 -> 16)."""
    ref = get_config("pi05", "dual_arm")
    model = None
    for layout in ("openpi", "lerobot"):
        idx = W.CheckpointIndex.from_shapes(fx.key_shapes(layout, fx.FULL))
        arch = W.pi05_arch(idx)
        assert (arch.layout, arch.vision, arch.backbone, arch.expert) == (layout, ref.vision, ref.backbone, ref.expert)
        assert arch.action_dim == 32 and not arch.state_proj
        cfg = W.pi05_config(idx, "dual_arm")
        assert cfg.name == "pi05" and cfg.num_image_tokens == 3 * 256
        if model is None:
            with torch.device("meta"):
                model = WayvlaModel(cfg, text_tokenizer=object())
        assert model.planner.backbone.embed_tokens.weight.is_meta
        pplan, prep = W.plan_planner_load(model.planner, idx)
        eplan, erep = W.plan_expert_load(model.expert, idx, trained_action_dim=16)
        assert {o for o, _, _ in pplan} == {n for n, _ in model.planner.named_parameters()} - {"first_query",
                                                                                              "first_query_gate"}
        sliced = {o: sl for o, _, sl in eplan if sl is not None}
        assert set(sliced) == {"action_in.weight", "action_out.weight", "action_out.bias"}
        used = {t for _, t, _ in pplan} | {t for _, t, _ in eplan}
        root = "model." if layout == "lerobot" else ""
        assert set(idx.meta) - used == {root + "paligemma_with_expert.gemma_expert.lm_head.weight"}
        assert len(eplan) == 18 * 11 + 2 + 8  # layers, final norm, the four flow projections
