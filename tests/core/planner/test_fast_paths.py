"""The inference paths against the eager reference.

- Planner: the inference path (``decode(..., fast=True)``, the default in eval mode: preallocated KV cache, tables
  built once per decode, fused derived weights) decodes the *same* greedy plans (token ids) as the reference path
  (``fast=False``: the training network's ``Gemma.forward`` over a growing cache), for Block-AR and Token-AR, on the
  tiny and small configs' random weights; its logits agree within 1e-4.
- Expert: ``sample(fast=True)`` agrees with the training network (``fast=False``: ``velocity`` at every step) within
  1e-4 (normalized action units) after 10 Euler steps.
- The bundled checkpoint gives the plans it gave before these paths existed (token ids pinned from the code of
  5403651 on four sim scenes) and the same expert actions within 1e-4 (rad / m).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from wayvla_core.models.configs import get_config
from wayvla_core.models.planner import PlannerModel
from wayvla_core.policy import Executor, Planner, random_init
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer
from wayvla_core.types import Observation, Waypoint

LOGIT_ATOL = 1e-4
ACTION_ATOL = 1e-4


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


def planner(config: str, profile: str, seed: int = 0) -> PlannerModel:
    cfg = get_config(config, profile)
    p = get_profile(profile)
    tok = WaypointTokenizer(p, NormStats(-np.ones(p.n_config), np.ones(p.n_config)), cfg.backbone.vocab_size)
    torch.manual_seed(seed)
    return PlannerModel(cfg, tok).eval()


def observation(model, seed: int, text: str) -> Observation:
    rng = np.random.default_rng(seed)
    p = model.profile
    imgs = {c: rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for c in model.cfg.cameras}
    state = np.concatenate([rng.uniform(-0.8, 0.8, p.n_config), np.full(p.n_gripper, 0.085)])
    return Observation(images=imgs, state=state, instruction=text)


@pytest.mark.parametrize("config,profile", [("tiny", "dual_arm"), ("tiny", "libero"), ("small", "dual_arm"),
                                            ("small", "libero")])
def test_fast_plans_equal_the_reference(config, profile):
    m = planner(config, profile)
    texts = ["put the banana on the shelf", "go"]  # different padding inside the batch
    x = m.prepare([observation(m, 0, texts[0]), observation(m, 1, texts[1])])
    with torch.inference_mode():
        for decoder, blocks in (("block_ar", 7), ("token_ar", 3 if config == "small" else 7)):
            for allow_end in (True, False):
                kw = dict(max_blocks=blocks, keep_logits=True, allow_end=allow_end)
                fast, ref = m.decode(x, decoder, fast=True, **kw), m.decode(x, decoder, fast=False, **kw)
                assert torch.equal(fast.raw_ids, ref.raw_ids), (decoder, allow_end)
                assert fast.ids == ref.ids and fast.passes == ref.passes
                for a, b in zip(fast.logits, ref.logits, strict=True):
                    assert torch.allclose(a, b, atol=LOGIT_ATOL), (a - b).abs().max()
                for pa, pb in zip(fast.prefix.kv, ref.prefix.kv, strict=True):  # the prefix the expert reads
                    assert torch.allclose(pa[0], pb[0], atol=1e-5) and torch.allclose(pa[1], pb[1], atol=1e-5)
    # the exact pass counts of fixed-horizon plans: 1 + 7 x value slots for Token-AR, 1 + 7 for Block-AR
    with torch.inference_mode():
        x1 = m.prepare([observation(m, 2, "open the drawer")])
        assert m.decode(x1, "block_ar", allow_end=False).passes == 8
        if config == "tiny":
            want = {"libero": 57, "dual_arm": 120}[profile]
            assert m.decode(x1, "token_ar", allow_end=False).passes == want


def test_sampled_plans_equal_the_reference_with_the_same_generator():
    m = planner("tiny", "dual_arm")
    x = m.prepare([observation(m, 3, "stack the red block on the blue one")])
    for decoder in ("block_ar", "token_ar"):
        a = m.decode(x, decoder, temperature=1.0, generator=torch.Generator().manual_seed(5), fast=True)
        b = m.decode(x, decoder, temperature=1.0, generator=torch.Generator().manual_seed(5), fast=False)
        assert torch.equal(a.raw_ids, b.raw_ids)


def test_derived_weights_follow_the_parameters():
    """The fused inference copies are rebuilt when a parameter changes in place or is loaded."""
    m = planner("tiny", "dual_arm")
    x = m.prepare([observation(m, 4, "go")])
    before = m.decode(x, "block_ar", keep_logits=True).logits[0]
    other = planner("tiny", "dual_arm", seed=1)
    m.load_state_dict(other.state_dict())
    after = m.decode(x, "block_ar", keep_logits=True).logits[0]
    ref = m.decode(x, "block_ar", keep_logits=True, fast=False).logits[0]
    assert not torch.allclose(before, after) and torch.allclose(after, ref, atol=LOGIT_ATOL)
    with torch.no_grad():
        m.backbone.layers[0].mlp.up_proj.weight.mul_(3.0)  # an optimizer step is an in-place update too
    fast = m.decode(x, "block_ar", keep_logits=True).logits[0]
    assert torch.allclose(fast, m.decode(x, "block_ar", keep_logits=True, fast=False).logits[0], atol=LOGIT_ATOL)


@pytest.mark.parametrize("config,mode", [("tiny", "ngm"), ("tiny", "suffix"), ("small", "ngm"), ("small", "naive")])
def test_fast_expert_equals_the_training_network(config, mode):
    model = random_init(config, conditioning=mode)
    with torch.no_grad():  # modulation and goal route away from their zero init, so every term counts
        for n, p in model.expert.named_parameters():
            if ".dense." in n or n.startswith(("ngm.out", "final_norm")):
                p.normal_(std=0.1)
    pm, ex, p = model.planner, model.expert, model.profile
    x = pm.prepare([observation(model, 5, "put the pepper in the left box"), observation(model, 6, "go")])
    with torch.inference_mode():
        cache = pm.prefill_fast(x)
        g = torch.Generator().manual_seed(0)
        state = torch.rand(2, p.action_dim, generator=g) * 2 - 1
        q = torch.rand(2, p.n_config, generator=g) * 2 - 1
        closed = torch.randint(0, 2, (2, p.n_gripper), generator=g)
        dur = torch.tensor([7, 30])
        noise = torch.randn(2, ex.horizon, ex.action_dim, generator=g)
        fast = ex.sample(cache.kv, cache.pad, state, q, closed, dur, noise=noise, steps=10, fast=True)
        ref = ex.sample(cache.kv, cache.pad, state, q, closed, dur, noise=noise, steps=10, fast=False)
    assert torch.allclose(fast, ref, atol=ACTION_ATOL), (fast - ref).abs().max()
    assert not torch.allclose(fast, noise, atol=1e-2)


def test_the_expert_modulation_schedule_follows_the_weights_and_the_step_count():
    """The cached per-step modulation (``ModSchedule``) is rebuilt when the time MLP or a norm's modulation changes
    in place (an optimizer step) and for another number of steps."""
    model = random_init("tiny", conditioning="ngm")
    ex, pm, p = model.expert, model.planner, model.profile
    with torch.no_grad():
        for n, q in ex.named_parameters():
            if ".dense." in n or n.startswith("ngm.out"):
                q.normal_(std=0.1)
    x = pm.prepare([observation(model, 7, "go")])
    g = torch.Generator().manual_seed(3)
    state, q = torch.rand(1, p.action_dim, generator=g) * 2 - 1, torch.rand(1, p.n_config, generator=g) * 2 - 1
    closed, dur = torch.zeros(1, p.n_gripper, dtype=torch.long), torch.tensor([9])
    noise = torch.randn(1, ex.horizon, ex.action_dim, generator=g)

    def both(steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.inference_mode():
            cache = pm.prefill_fast(x)
            return tuple(ex.sample(cache.kv, cache.pad, state, q, closed, dur, noise=noise, steps=steps, fast=f)
                         for f in (True, False))

    fast, ref = both(6)
    assert torch.allclose(fast, ref, atol=ACTION_ATOL)
    with torch.no_grad():
        ex.time_in.weight.mul_(2.0)
        ex.blocks[0].input_layernorm.dense.bias.add_(0.3)
    changed, ref2 = both(6)
    assert not torch.allclose(changed, fast, atol=1e-3) and torch.allclose(changed, ref2, atol=ACTION_ATOL)
    other, ref3 = both(3)
    assert torch.allclose(other, ref3, atol=ACTION_ATOL)


def test_mask_tables_kept_per_layout_stay_bounded_and_right_after_eviction():
    """A node that hears many instructions keeps the tables of the last few prefix layouts only (``pad_keyed``), and a
    layout evicted and seen again gives the reference prefix."""
    from wayvla_core.models.gemma import PAD_KEYED_ENTRIES

    m = planner("tiny", "dual_arm")
    texts = ["g" * (i + 1) for i in range(PAD_KEYED_ENTRIES + 4)]  # one prefix length each (tiny: up to 16 bytes)
    with torch.inference_mode():
        for t in texts:
            m.prefill_fast(m.prepare([observation(m, 1, t)]))
        assert len(m.__dict__["_prefix_tables"]) == PAD_KEYED_ENTRIES
        batches = [[texts[0]],  # evicted long ago
                   ["ggg", "ggggg"], ["ggggg", "ggg"]]  # one shape, two paddings: the values are the key
        for batch in batches:
            x = m.prepare([observation(m, i, t) for i, t in enumerate(batch)])
            fast, ref = m.prefill_fast(x), m.prefill(x)
            valid = ~ref.pad[:, None, :, None]  # padded positions' K/V are never read
            for (kf, vf), (kr, vr) in zip(fast.kv, ref.kv, strict=True):
                assert torch.allclose(kf * valid, kr * valid, atol=1e-5), batch
                assert torch.allclose(vf * valid, vr * valid, atol=1e-5), batch


def test_grouped_attention_is_sdpa_for_every_head_grouping():
    """The attention written out for exported graphs (query heads grouped per K/V head, nothing expanded) is SDPA's
    with ``enable_gqa``, a masked key included."""
    import torch.nn.functional as F

    from wayvla_core.models.gemma import grouped_attention

    g = torch.Generator().manual_seed(0)
    for heads, kv_heads, t, keys in ((2, 1, 36, 81), (8, 1, 1, 300), (4, 4, 5, 20), (8, 2, 7, 30)):
        q = torch.randn(2, heads, t, 16, generator=g)
        k, v = torch.randn(2, 2, kv_heads, keys, 16, generator=g).unbind(0)
        bias = torch.zeros(2, 1, t, keys)
        bias[..., -3:] = float("-inf")
        want = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=0.25, enable_gqa=heads != kv_heads)
        assert torch.allclose(grouped_attention(q, k, v, bias, 0.25), want, atol=1e-6)
        assert torch.allclose(grouped_attention(q, k, v, None, 0.25),
                              F.scaled_dot_product_attention(q, k, v, scale=0.25, enable_gqa=heads != kv_heads),
                              atol=1e-6)


def test_batched_flow_samples_run_on_the_fast_path():
    model = random_init("tiny")
    planner_ = Planner(model)
    one, three = Executor.sharing(planner_, seed=0), Executor.sharing(planner_, seed=0, samples=3)
    o = observation(model, 7, "go")
    wp = Waypoint(o.state[: model.profile.n_config] + 0.05, np.array([False, True]), 9)
    a1, a3 = one.actions(o, None, o.state, wp), three.actions(o, None, o.state, wp)
    assert a1.shape == a3.shape == (model.cfg.action_horizon, model.profile.action_dim)
    assert np.all(np.isfinite(a3))


# --- the bundled checkpoint: the same plans as before ---------------------------------------------------------
# sha256 of the bundled model.safetensors these were pinned on; another bundle only gets the fast == reference check
BUNDLE_SHA256 = "219c29e08d82bccc89eb2204ab296ded00720b91884f355c6354e5c8251ff0db"  # visfz_mt2_rv_mix2
SCENES = [("pepper_banana", 9000), ("pepper_banana", 9001), ("pepper_swap", 9000), ("shelf_placement", 9000)]
# sha1 of json.dumps(greedy plan token ids), from the eager reference path (fast=False) of the commit that bundled it
# (the paths' agreement is checked below on every bundle; the first pins were from the eager code of 5403651)
PINNED_PLANS = {
    "pepper_banana_9000_block_ar": "59dbd92550e06eb9", "pepper_banana_9000_token_ar": "a80ee14f0b5295ae",
    "pepper_banana_9001_block_ar": "94c05870d35d0649", "pepper_banana_9001_token_ar": "fe8adb2d4c19f5f3",
    "pepper_swap_9000_block_ar": "85c231aaf6a4aaa0", "pepper_swap_9000_token_ar": "f87b7c9fde330b7d",
    "shelf_placement_9000_block_ar": "15763367d51b294b", "shelf_placement_9000_token_ar": "2ac2012b6d931e22",
}
# pepper_banana 9000: the expert's actions (steps 0, 7, 15) toward the first Block-AR waypoint, noise seed 9000
PINNED_ACTIONS = [
    [0.00791, 0.3406, 0.00241, 1.73807, 0.00521, 1.008, 0.00052, 0.00533, 0.33797, 0.00043, 1.74805, 0.00855,
     1.00519, -0.00059, 0.0852, 0.0851],
    [-0.01073, 0.39384, -0.00539, 1.75404, -0.0007, 0.95264, -0.00576, 0.02391, 0.39521, 0.02105, 1.80214, 0.01129,
     0.92726, 0.01319, 0.08488, 0.0849],
    [-0.03808, 0.52981, -0.01452, 1.778, -0.00676, 0.79981, -0.01379, 0.06374, 0.52699, 0.05961, 1.91254, -0.06818,
     0.69311, 0.02555, 0.08511, 0.08537],
]


def test_bundled_checkpoint_plans_are_unchanged():
    from wayvla_core.policy_spec import default_checkpoint, load_model
    from wayvla_sim.sim import DualArmSim

    path = default_checkpoint()
    assert path is not None, "the bundled checkpoint (wayvla_core/checkpoints/default) is missing"
    pinned = hashlib.sha256(Path(path, "model.safetensors").read_bytes()).hexdigest() == BUNDLE_SHA256
    model, _ = load_model("")
    pl = Planner(model)
    ex = Executor.sharing(pl, seed=0)
    pm = model.planner
    sim = DualArmSim(image_size=model.cfg.image_size, cameras=model.cfg.cameras)
    try:
        for task, seed in SCENES:
            text = sim.reset(task, seed)
            o = Observation({c: sim.render(c) for c in model.cfg.cameras}, sim.joint_positions(), text)
            for decoder in ("block_ar", "token_ar"):
                with torch.inference_mode():
                    x = pm.prepare([pl._observation(o, None)])
                    fast, ref = pm.decode(x, decoder, fast=True), pm.decode(x, decoder, fast=False)
                assert fast.ids == ref.ids, (task, seed, decoder)
                if pinned:
                    digest = hashlib.sha1(json.dumps(fast.ids[0]).encode()).hexdigest()[:16]
                    assert digest == PINNED_PLANS[f"{task}_{seed}_{decoder}"], (task, seed, decoder)
            if (task, seed) == SCENES[0]:
                wp = pl.plan(o, decoder="block_ar").waypoints[0]  # through the policy object a node calls
                noise = np.random.default_rng(seed).standard_normal((model.cfg.action_horizon,
                                                                     model.profile.action_dim))
                a = ex.actions(o, None, o.state, wp, noise=noise)
                if pinned:
                    assert np.allclose(a[[0, 7, 15]], PINNED_ACTIONS, atol=ACTION_ATOL), \
                        np.abs(a[[0, 7, 15]] - PINNED_ACTIONS).max()
    finally:
        sim.close()


# --- bench/gpu.py: its logic on a CPU -------------------------------------------------------------------------
def _gpu_bench():
    import sys

    bench = str(Path(__file__).resolve().parents[3] / "bench")
    if bench not in sys.path:
        sys.path.insert(0, bench)
    import gpu

    return gpu


def test_gpu_bench_runs_its_calls_and_floors_on_a_cpu(capsys):
    gpu = _gpu_bench()
    out = gpu.main(["--device", "cpu", "--config", "tiny", "--dtype", "float32", "--profile", "libero",
                    "--repeats", "1", "--warmup", "0", "--steps", "2"])
    text = capsys.readouterr().out
    assert "passes_block_ar: 8 passes" in text and "passes_token_ar: 57 passes" in text
    for k in ("plan_block_ar", "plan_token_ar", "expert_segment", "expert_denoise"):
        assert f"{k}_tiny_floor:" in text and f"{k}_tiny_over_floor:" in text
        assert 0 < out[f"{k}_floor"] < out[k]
    with pytest.raises(SystemExit, match="no CUDA device") if not torch.cuda.is_available() else _nothing():
        gpu.main(["--config", "tiny", "--repeats", "1"])


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_gpu_bench_charges_each_pass_its_weights_pi05_on_the_meta_device():
    gpu = _gpu_bench()
    model = gpu.build("pi05", "libero", torch.device("meta"), torch.bfloat16)
    b = gpu.pass_bytes(model)
    layers = 1_981_884_416  # Gemma-2B without its embedding table (the final norm included)
    heads = sum(len(getattr(model.planner, f"head_{f}")) for f in model.planner.readout) * 2048
    assert b["pass_block_ar"] == 2 * (layers + heads)  # bf16: 2 bytes a weight
    assert 2 * (layers + 0.40e9) < b["prefill"] < 2 * (layers + 0.43e9)  # + SigLIP So400m and the projector
    assert 2 * 0.30e9 < b["expert_step"] < 2 * 0.45e9  # the Gemma-300M expert's layers
    # the H100 figure of the issue: a Block-AR plan's floor is ~10-20 ms at 2-3.35 TB/s
    plan = b["prefill"] + 7 * b["pass_block_ar"]
    assert 9e-3 < plan / 3.35e12 < plan / 2.0e12 < 20e-3
