"""Policy objects (Planner / Executor), the coupled model's loss, and checkpoint directories."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from wayvla_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from wayvla_core.policy import Executor, Planner, random_init
from wayvla_core.types import Observation, Waypoint

RNG = np.random.default_rng(0)
CAMS = ("external", "left_wrist", "right_wrist")


def observation(model, h: int = 120, w: int = 160, seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    lim = model.profile.limits()
    state = lim.position_lo + (lim.position_hi - lim.position_lo) * rng.uniform(0.3, 0.7, model.profile.action_dim)
    imgs = {c: rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for c in CAMS}
    return Observation(images=imgs, state=state, instruction="put the pepper on the shelf", stamp_s=1.0)


def waypoint(model, obs: Observation) -> Waypoint:
    n = model.profile.n_config
    return Waypoint(q=obs.state[:n] + 0.1, gripper_closed=np.array([True, False]), duration=12)


def trained_like(conditioning: str = "ngm", seed: int = 0):
    """A random model whose zero-initialized parts are perturbed, so every weight matters for the outputs."""
    m = random_init("tiny", "dual_arm", conditioning=conditioning, seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in m.named_parameters():
            if ".dense." in name or "ngm.out" in name or "first_query_gate" in name:
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    return m


def test_planner_and_executor_from_random_init():
    m = random_init("tiny", "dual_arm")
    planner = Planner(m)
    obs = observation(m, 480, 640)  # camera images arrive at any size
    plan = planner.plan(obs)
    assert 1 <= plan.backbone_passes <= 8 and plan.decoder == "block_ar"
    assert planner.plan(obs, decoder="token_ar").decoder == "token_ar"
    for wp in plan.waypoints:
        assert wp.q.shape == (14,) and wp.gripper_closed.shape == (2,) and 1 <= wp.duration <= 32
    ex = Executor.sharing(planner, seed=0)
    assert ex.model is planner.model  # co-located: one model in memory
    wp = plan.waypoints[0] if plan.waypoints else waypoint(m, obs)
    a = ex.actions(obs, None, obs.state, wp)
    assert a.shape == (32, 16) and np.all(np.isfinite(a))


def test_executor_output_is_in_robot_units():
    """Executor = normalize inputs with the NormStats, sample in the normalized domain, unnormalize."""
    m = trained_like()
    ex = Executor(m)
    obs = observation(m, m.cfg.image_size, m.cfg.image_size)  # already at the model's size: no resize differences
    wp = waypoint(m, obs)
    noise = RNG.standard_normal((32, 16))
    a = ex.actions(obs, None, obs.state, wp, noise=noise)
    ns, n = m.norm_stats, m.profile.n_config
    with torch.no_grad():
        cache = m.planner.prefill(m.planner.prepare([obs]))
        y = m.expert.sample(
            cache.kv, cache.pad, torch.tensor(ns.normalize(obs.state)[None], dtype=torch.float32),
            torch.tensor(ns.normalize(np.concatenate([wp.q, obs.state[n:]]))[None, :n], dtype=torch.float32),
            torch.tensor(wp.gripper_closed[None]), torch.tensor([wp.duration]),
            torch.tensor(noise[None], dtype=torch.float32))
    assert np.allclose(a, ns.unnormalize(y[0].numpy().astype(np.float64)), atol=1e-5)
    assert np.abs(a - obs.state).max() > 1e-3  # not the normalized values passed through


def test_prefix_is_computed_once_per_segment_and_reused_from_the_planner():
    m = trained_like()
    planner = Planner(m)
    ex = Executor.sharing(planner)
    obs = observation(m)
    calls = {"backbone": 0, "expert": 0}
    m.planner.backbone.register_forward_hook(lambda *_: calls.__setitem__("backbone", calls["backbone"] + 1))
    m.expert.action_out.register_forward_hook(lambda *_: calls.__setitem__("expert", calls["expert"] + 1))
    noise = RNG.standard_normal((32, 16))
    wp = waypoint(m, obs)
    a = ex.actions(obs, None, obs.state, wp, noise=noise)
    assert calls == {"backbone": 1, "expert": 10}  # one prefill, ten denoising steps over it
    planner.plan(obs)
    calls.update(backbone=0, expert=0)
    b = ex.actions(obs, None, obs.state, wp, noise=noise, prefix=planner.last_prefix)
    assert calls == {"backbone": 0, "expert": 10}  # the planner's prefill serves the first segment
    assert np.allclose(a, b, atol=1e-5)
    other = obs.state + 0.05
    with pytest.raises(ValueError, match="another state"):
        ex.actions(obs, None, other, wp, prefix=planner.last_prefix)


def test_policy_input_errors():
    m = random_init("tiny", "dual_arm")
    ex, obs = Executor(m), observation(m)
    wp = waypoint(m, obs)
    with pytest.raises(ValueError, match="state has 3 entries"):
        ex.actions(obs, None, np.zeros(3), wp)
    with pytest.raises(ValueError, match="duration"):
        ex.actions(obs, None, obs.state, Waypoint(wp.q, wp.gripper_closed, 33))
    with pytest.raises(ValueError, match="noise must have shape"):
        ex.actions(obs, None, obs.state, wp, noise=np.zeros((31, 16)))
    with pytest.raises(ValueError, match="camera"):
        ex.actions(Observation({"external": obs.images["external"]}, obs.state, "x"), None, obs.state, wp)
    with pytest.raises(ValueError, match="instruction"):
        Planner(m).plan(Observation(obs.images, obs.state, ""))
    with pytest.raises(ValueError, match="decoder"):
        Planner(m).plan(obs, decoder="beam")


def test_save_load_gives_identical_outputs(tmp_path: Path):
    m = trained_like("ngm")
    m.set_sigma_delta(np.linspace(0.2, 0.9, 14))
    path = save_checkpoint(tmp_path / "ck", m, metadata={"command": "test", "data_seed": 3})
    cfg = json.loads((path / "config.json").read_text())
    assert cfg["model"]["conditioning"] == "ngm" and cfg["profile"] == "dual_arm"
    assert np.allclose(cfg["sigma_delta"], np.linspace(0.2, 0.9, 14)) and cfg["metadata"]["data_seed"] == 3
    assert set(cfg["norm_stats"]) == {"q01", "q99"}
    obs = observation(m)
    noise = RNG.standard_normal((32, 16))
    p1, p2 = Planner(m), Planner.from_checkpoint(path)
    assert np.allclose(p2.model.sigma_delta, m.sigma_delta)
    plan1, plan2 = p1.plan(obs), p2.plan(obs)
    assert [w.q.tolist() for w in plan1.waypoints] == [w.q.tolist() for w in plan2.waypoints]
    a1 = Executor(m).actions(obs, None, obs.state, waypoint(m, obs), noise=noise)
    a2 = Executor.from_checkpoint(path).actions(obs, None, obs.state, waypoint(m, obs), noise=noise)
    assert np.array_equal(a1, a2)
    # fp16 weights: half the size, close outputs
    p16 = save_checkpoint(tmp_path / "ck16", m, fp16=True)
    assert (p16 / "model.safetensors").stat().st_size < 0.6 * (path / "model.safetensors").stat().st_size
    a3 = Executor.from_checkpoint(p16).actions(obs, None, obs.state, waypoint(m, obs), noise=noise)
    assert np.allclose(a1, a3, atol=1e-2 * (np.abs(a1).max() + 1))


def test_checkpoint_errors(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "nope")
    m = random_init("tiny", "dual_arm", conditioning="ngm")
    good = save_checkpoint(tmp_path / "good", m)

    def variant(name: str) -> Path:
        return Path(shutil.copytree(good, tmp_path / name))

    p = variant("noweights")
    (p / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="lacks model.safetensors"):
        load_checkpoint(p)
    p = variant("truncated")
    data = (p / "model.safetensors").read_bytes()
    (p / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(p)
    p = variant("garbage")
    (p / "model.safetensors").write_bytes(b"\xff" * 64)
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(p)
    p = variant("badjson")
    (p / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json is corrupted"):
        load_checkpoint(p)
    p = variant("othermode")  # weights of an NGM expert, config of a suffix one: unexpected ngm.* keys
    cfg = json.loads((p / "config.json").read_text())
    cfg["model"]["conditioning"] = "suffix"
    (p / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"unexpected \d+ key\(s\), e\.g\. \['expert\.ngm"):
        load_checkpoint(p)
    p = variant("othershape")
    cfg = json.loads((p / "config.json").read_text())
    cfg["model"]["expert"]["mlp_dim"] = 96
    (p / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"key 'expert\.blocks\.0\.mlp\.\w+_proj\.weight' has shape \(\d+, \d+\) "
                       r"in the checkpoint but \(\d+, \d+\) in the model"):
        load_checkpoint(p)


def test_suffix_weights_initialize_an_ngm_model_only_when_allowed():
    from wayvla_core.checkpoint import load_into

    suffix, ngm = trained_like("suffix", seed=1), random_init("tiny", "dual_arm", conditioning="ngm", seed=2)
    with pytest.raises(CheckpointError, match=r"missing \d+ key\(s\), e\.g\. \['expert\.ngm"):
        load_into(ngm, suffix.state_dict())
    load_into(ngm, suffix.state_dict(), may_lack=("expert.ngm.", "expert.null_"))
    assert torch.equal(ngm.expert.action_out.weight, suffix.expert.action_out.weight)
    assert torch.count_nonzero(ngm.expert.ngm.out.weight) == 0  # the new route keeps its zero init


def test_joint_loss_and_knowledge_insulation(demo_root: Path):
    from wayvla_core.data.dataset import DemoDataset, collate

    m = trained_like("ngm")
    cfg = m.cfg
    kw = dict(image_size=cfg.image_size, cameras=cfg.cameras, vocab_size=cfg.backbone.vocab_size, progress=False)
    dp = DemoDataset(demo_root, "dual_arm", "planner", **kw)
    de = DemoDataset(demo_root, "dual_arm", "expert", tokenizer=dp.tokenizer, **kw)
    bp, be = collate([dp[i] for i in range(4)]), collate([de[i] for i in range(4)])
    torch.manual_seed(0)
    out = m(bp, be)
    assert out["loss"].item() == pytest.approx(out["ce"].item() + 1.7 * out["fm"].item(), rel=1e-5)

    def backbone_grad(ki: bool) -> float:
        m.knowledge_insulation = ki
        m.zero_grad()
        m.expert_loss(be).backward()
        return sum(p.grad.abs().sum().item() for p in m.planner.backbone.parameters() if p.grad is not None)

    assert backbone_grad(False) > 0  # the paper's variant: FM reaches the backbone
    assert backbone_grad(True) == 0  # knowledge insulation: it does not
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.expert.parameters())


def test_executor_noise_is_reproducible_only_when_seeded():
    m = trained_like()
    obs = observation(m)
    wp = waypoint(m, obs)
    a, b = (Executor(m, seed=7).actions(obs, None, obs.state, wp) for _ in range(2))
    c, d = (Executor(m).actions(obs, None, obs.state, wp) for _ in range(2))
    assert np.array_equal(a, b) and not np.allclose(c, d)
    state = torch.get_rng_state()
    random_init("tiny", "dual_arm", seed=1)
    assert torch.equal(state, torch.get_rng_state())  # building a policy leaves the global RNG alone


def test_sampled_plans_are_reproducible_by_seed_and_greedy_ones_do_not_sample():
    m = trained_like(seed=3)
    obs = observation(m)

    def plan(temperature: float, seed: int) -> list:
        p = Planner(m, temperature=temperature, seed=seed).plan(obs)
        return [(tuple(np.round(w.q, 6)), tuple(w.gripper_closed), w.duration) for w in p.waypoints]

    assert plan(1.0, 7) == plan(1.0, 7)  # the planner's own generator, not torch's global one
    assert len({str(plan(1.0, s)) for s in range(4)}) > 1
    assert plan(0.0, 1) == plan(0.0, 2)


def test_waypoint_pull_ends_the_segment_at_the_waypoint_and_keeps_the_grippers():
    m = trained_like(seed=4)
    ex = Executor(m, seed=0)
    obs = observation(m)
    wp = waypoint(m, obs)
    free = ex.actions(obs, None, obs.state, wp)
    ex.generator.manual_seed(0)
    ex.waypoint_pull = 1.0
    pulled = ex.actions(obs, None, obs.state, wp)
    n, d = m.profile.n_config, wp.duration
    assert np.abs(free[d - 1, :n] - wp.q).max() > 1e-3  # an untrained expert misses the waypoint
    np.testing.assert_allclose(pulled[d - 1:, :n] - free[d - 1:, :n], np.broadcast_to(wp.q - free[d - 1, :n],
                                                                                       (free.shape[0] - d + 1, n)))
    np.testing.assert_allclose(pulled[d - 1, :n], wp.q)
    np.testing.assert_allclose(pulled[0, :n] - free[0, :n], (wp.q - free[d - 1, :n]) / d)  # ramped in
    np.testing.assert_array_equal(pulled[:, n:], free[:, n:])
    ex.generator.manual_seed(0)
    ex.waypoint_pull = 0.5
    half = ex.actions(obs, None, obs.state, wp)
    np.testing.assert_allclose(half[d - 1, :n], (free[d - 1, :n] + wp.q) / 2)
    ex.waypoint_pull = 1.5
    with pytest.raises(ValueError, match="waypoint pull must be in"):
        ex.actions(obs, None, obs.state, wp)


def test_averaged_flow_samples_are_the_mean_of_single_draws_in_one_batched_call():
    """Executor(samples=N): one batched expert call whose actions are the mean of the N single-draw chunks (the
    same noises, each through the one-sample path); fixed noise stays one draw; N < 1 is refused."""
    m = trained_like(seed=5)
    obs = observation(m)
    wp = waypoint(m, obs)
    ex = Executor(m, seed=3, samples=4)
    mean = ex.actions(obs, None, obs.state, wp)
    eps = torch.randn((4, 32, 16), generator=torch.Generator().manual_seed(3)).numpy()  # the draws it made
    one = Executor(m, samples=1)
    singles = np.stack([one.actions(obs, None, obs.state, wp, noise=e) for e in eps])
    np.testing.assert_allclose(mean, singles.mean(0), atol=1e-5)
    assert np.abs(singles - singles.mean(0)).max() > 1e-3  # the draws differ: the mean is not any one of them
    np.testing.assert_allclose(ex.actions(obs, None, obs.state, wp, noise=eps[0]), singles[0], atol=1e-5)
    with pytest.raises(ValueError, match="samples must be >= 1"):
        Executor(m, samples=0)

