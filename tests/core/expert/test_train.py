"""wayvla-train: a short run on synthetic demonstrations lowers its losses, resumes exactly, runs LoRA and DDP; the
read-outs, the frame pool and the vision stages. (The config's checks and the recipe stages: test_train_recipes.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from wayvla_core import train as train_mod
from wayvla_core.checkpoint import load_checkpoint
from wayvla_core.models.vla import WayvlaModel
from wayvla_core.policy import Executor, Planner, random_init
from wayvla_core.training import data as data_mod
from wayvla_core.training.data import Data, batch_indices, planner_batch
from wayvla_core.training.model import apply_lora, init_from_pi05, merged_state_dict, model_config
from wayvla_core.types import Observation

FAST = ["--config", "tiny", "--batch-planner", "6", "--batch-expert", "6", "--threads", "1", "--val-every", "10"]


def run(demo_root: Path, out: Path, *extra: str) -> int:
    return train_mod.main([*FAST, "--data", str(demo_root), "--out", str(out), *extra])


def test_short_run_lowers_losses_and_writes_a_usable_checkpoint(demo_root: Path, tmp_path: Path, capsys):
    out = tmp_path / "ck"
    assert run(demo_root, out, "--steps", "40", "--lr", "3e-3", "--warmup", "4", "--save-every", "20") == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    tr = [r for r in log if "ce" in r]
    assert len(tr) == 40 and [r["step"] for r in tr] == list(range(1, 41))
    for key in ("ce", "fm"):
        first, last = np.mean([r[key] for r in tr[:5]]), np.mean([r[key] for r in tr[-5:]])
        assert last < 0.85 * first, f"{key} did not fall: {first:.3f} -> {last:.3f}"
    val = [r for r in log if "val_loss" in r]
    # held-out episodes of random synthetic motions: validation is measured, not expected to generalize
    assert [r["step"] for r in val] == [10, 20, 30, 40] and all(np.isfinite(r["val_loss"]) for r in val)
    lrs = [r["lr"] for r in tr]
    assert max(lrs) == pytest.approx(3e-3, rel=0.05) and lrs[-1] < 0.2 * max(lrs)  # warm-up, then cosine decay
    assert (out / "losses.png").stat().st_size > 1000
    cfg = json.loads((out / "config.json").read_text())
    meta = cfg["metadata"]
    assert meta["step"] == 40 and meta["data_seed"] == 0 and "command" in meta and "git_revision" in meta
    assert len(meta["val_episodes"]) == 1 and len(meta["episodes"]) == 3
    assert "1 held-out episode" in capsys.readouterr().out
    planner = Planner.from_checkpoint(out)
    assert np.all(planner.model.sigma_delta > 0) and not np.allclose(planner.model.sigma_delta, 1.0)
    obs = Observation({c: np.zeros((48, 64, 3), np.uint8) for c in ("external", "left_wrist")},
                      planner.model.norm_stats.q01 * 0.5 + planner.model.norm_stats.q99 * 0.5, "pick up the pepper")
    plan = planner.plan(obs)
    if plan.waypoints:
        assert Executor.sharing(planner).actions(obs, None, obs.state, plan.waypoints[0]).shape == (32, 16)


def test_first_window_share_of_the_planner_batch(demo_root: Path):
    cfg = train_mod.parse_args([*FAST, "--data", str(demo_root), "--out", "unused", "--first-window-frac", "0.5"])
    data = Data(cfg, model_config(cfg), show=False)
    assert data.first_windows and all(data.planner.index[data.train["planner"].indices[j]][1] == 0
                                      for j in data.first_windows)
    firsts = set(data.first_windows)
    for step in range(5):
        idx = planner_batch(data, cfg, step, 0, 1)
        assert len(idx) == 6 and sum(i in firsts for i in idx[:3]) == 3
        assert idx == planner_batch(data, cfg, step, 0, 1)  # the same batch on a resumed run
    cfg = cfg.with_(**{"augment.first_window_frac": 0.0})
    assert planner_batch(data, cfg, 0, 0, 1) == batch_indices(len(data.train["planner"]), 6, 0, cfg.seed, 0, 1)


def one_object(k: int) -> dict:
    return {"initial_positions_m": {"a": [0.1 * k, -0.1, 0.02]}}


def two_objects(k: int) -> dict:
    return {"initial_positions_m": {"a": [0.1 * k, -0.1, 0.02], "b": [-0.2, 0.05 * k, 0.02]}}


def labelled_copy(demo_root: Path, dest: Path, labels=one_object) -> Path:
    """The demos copied to ``dest``, episode k's objects.json being ``labels(k)`` (positions that differ by episode)."""
    import shutil

    shutil.copytree(demo_root, dest, ignore=shutil.ignore_patterns(".wayvla_cache"))
    for k, ep in enumerate(sorted(p for p in dest.iterdir() if (p / "episode.json").exists())):
        (ep / "objects.json").write_text(json.dumps(labels(k)))
    return dest


def test_object_loss_needs_labels_trains_and_is_not_saved(demo_root: Path, tmp_path: Path, capsys, monkeypatch):
    assert run(demo_root, tmp_path / "none", "--steps", "1", "--object-weight", "1.0") == 2
    assert "wayvla-sim-demos --annotate" in capsys.readouterr().err
    data = labelled_copy(demo_root, tmp_path / "data", two_objects)
    out = tmp_path / "ck"
    assert run(data, out, "--steps", "30", "--lr", "3e-3", "--warmup", "3", "--object-weight", "1.0") == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    obj = [r["obj"] for r in log if "obj" in r]
    assert len(obj) == 30 and np.mean(obj[-5:]) < 0.5 * np.mean(obj[:5])
    model = load_checkpoint(out)  # the head is training-only: the checkpoint loads into a plain model
    assert model.object_head is None and not any(k.startswith("object_head.") for k in model.state_dict())
    # the read-out on the vision encoder's tokens alone: it trains (and is not saved either)
    out_vis = tmp_path / "ck_vis"
    assert run(data, out_vis, "--steps", "30", "--lr", "3e-3", "--warmup", "3", "--object-vision-weight", "1.0") == 0
    log = [json.loads(line) for line in (out_vis / "train_log.jsonl").read_text().splitlines()]
    vis = [r["obj_vision"] for r in log if "obj_vision" in r]
    assert len(vis) == 30 and np.mean(vis[-5:]) < 0.5 * np.mean(vis[:5])
    assert not any(k.startswith("object_head.") for k in load_checkpoint(out_vis).state_dict())
    # --object-first-block: the plan read-out sees the first block's positions only, every step
    seen: list[int] = []
    real = WayvlaModel.object_loss

    def spy(self, h, hpad, batch, head=None, **kw):
        if head is None:
            seen.append(h.shape[1])
        return real(self, h, hpad, batch, head, **kw)

    monkeypatch.setattr(WayvlaModel, "object_loss", spy)
    assert run(data, tmp_path / "ck_all", "--steps", "2", "--object-weight", "1.0") == 0
    block_len = model.profile.block_len
    assert max(seen) > block_len  # by default every plan position
    seen.clear()
    assert run(data, tmp_path / "ck_first", "--steps", "2", "--object-weight", "1.0", "--object-first-block") == 0
    assert len(seen) >= 2 and set(seen) == {block_len}
    with pytest.raises(SystemExit):  # the flag alone would change nothing: refused
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-first-block"])


def test_read_out_heads_start_from_the_init_runs_where_asked(demo_root: Path, tmp_path: Path, capsys) -> None:
    import shutil

    data = labelled_copy(demo_root, tmp_path / "data", two_objects)
    parent = tmp_path / "parent"
    assert run(data, parent, "--steps", "30", "--lr", "3e-3", "--warmup", "3", "--object-weight", "1.0") == 0

    def first_obj(name: str, *extra: str) -> float:
        out = tmp_path / name
        assert run(data, out, "--steps", "1", "--init", str(parent), "--object-weight", "1.0", *extra) == 0
        return json.loads((out / "train_log.jsonl").read_text().splitlines()[0])["obj"]

    # a new head reads the objects as badly as at the parent's start; the parent's reads them as it ended
    trained = np.mean([json.loads(line)["obj"] for line in (parent / "train_log.jsonl").read_text().splitlines()
                       if "obj" in json.loads(line)][-5:])
    kept, new = first_obj("kept", "--object-heads-from-init"), first_obj("new")
    assert kept < 0.5 * new and kept < 3 * trained
    assert "read-out heads from" in capsys.readouterr().out
    # other targets (the first block's positions only), an export without the run's state, no --init: refused
    capsys.readouterr()
    assert run(data, tmp_path / "other", "--steps", "1", "--init", str(parent), "--object-weight", "1.0",
               "--object-first-block", "--object-heads-from-init") == 2
    assert "object_first_block" in capsys.readouterr().err
    export = tmp_path / "export"
    export.mkdir()
    for f in ("config.json", "model.safetensors"):
        shutil.copy(parent / f, export / f)
    assert run(data, tmp_path / "from_export", "--steps", "1", "--init", str(export), "--object-weight", "1.0",
               "--object-heads-from-init") == 2
    assert "has no train_state.pt" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-weight", "1.0",
                              "--object-heads-from-init"])


def test_object_loss_counts_the_yaw_only_where_it_decides_the_grasp() -> None:
    """Positions in dm for every valid object; (cos n*yaw, sin n*yaw) x the yaw weight for those whose yaw counts."""
    model = random_init("tiny")
    model.add_object_head(3, 1.0, yaw_weight=0.5)
    width = model.cfg.backbone.width
    head = torch.nn.Linear(width, 12)
    with torch.no_grad():  # reads out [x, y, c, s] = [0.1, 0, 1, 0] for every object, whatever the hidden state
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.1, 0.0, 1.0, 0.0] * 3))
    h = torch.randn(1, 2, width)
    labels = torch.tensor([[[0.03, 0.0, 1.0, 0.0],  # 2 cm off in x (0.2 dm -> 0.04 dm^2 against 0.1 dm read)
                            [0.01, 0.0, -1.0, 0.0],  # on the spot, the yaw a half symmetry turn away: (2, 0) -> 4
                            [5.0, 5.0, 0.0, 1.0]]])  # not valid at all: ignored
    valid = torch.tensor([[[True, False], [True, True], [False, False]]])
    loss, metrics = model.object_loss(h, None, {"objects": labels, "objects_valid": valid}, head, name="obj_vision")
    assert float(loss) == pytest.approx((0.04 + 0.0) / 2 + 0.5 * 4.0, rel=1e-5)
    assert float(metrics["obj_vision_yaw"]) == pytest.approx(4.0, rel=1e-5)  # unweighted, under its read-out's name
    model.object_yaw_weight = 0.0  # positions only: the yaw outputs do not count
    loss, metrics = model.object_loss(h, None, {"objects": labels, "objects_valid": valid}, head)
    assert float(loss) == pytest.approx(0.02, rel=1e-5) and metrics == {}


def test_object_yaw_loss_needs_yaw_labels_and_trains(demo_root: Path, tmp_path: Path, capsys) -> None:
    import shutil

    data = tmp_path / "data"
    shutil.copytree(demo_root, data, ignore=shutil.ignore_patterns(".wayvla_cache"))
    eps = sorted(p for p in data.iterdir() if (p / "episode.json").exists())
    for k, ep in enumerate(eps):  # positions only (objects.json before yaws): the yaw loss is refused
        (ep / "objects.json").write_text(json.dumps({"initial_positions_m": {"a": [0.1 * k, -0.1, 0.02]}}))
    assert run(data, tmp_path / "none", "--steps", "1", "--object-weight", "1", "--object-yaw-weight", "1") == 2
    assert "wayvla-sim-demos --annotate" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a yaw weight without a localization loss would change nothing
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-yaw-weight", "1"])
    for k, ep in enumerate(eps):
        (ep / "objects.json").write_text(json.dumps({"initial_positions_m": {"a": [0.1 * k, -0.1, 0.02]},
                                                     "initial_yaw_rad": {"a": 0.7 * k}, "yaw_symmetry": {"a": 2}}))
    out = tmp_path / "ck"
    assert run(data, out, "--steps", "30", "--lr", "3e-3", "--warmup", "3", "--object-weight", "1",
               "--object-yaw-weight", "1") == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    obj = [r["obj"] for r in log if "obj" in r]
    assert len(obj) == 30 and np.mean(obj[-5:]) < 0.5 * np.mean(obj[:5])
    yaw = [r["obj_yaw"] for r in log if "obj_yaw" in r]  # the yaw error has its own line in the log
    assert len(yaw) == 30 and all(0.0 <= v <= 4.0 for v in yaw) and "obj_vision_yaw" not in log[0]


def test_interrupted_run_resumes_to_the_same_weights(demo_root: Path, tmp_path: Path, monkeypatch):
    args = ["--steps", "12", "--save-every", "6", "--conditioning", "ngm", "--lr", "1e-3"]
    assert run(demo_root, tmp_path / "straight", *args) == 0
    real, calls = data_mod.collate_subset, {"n": 0}

    def interrupt(ds, idx):  # Ctrl-C during step 9 (two batches per step)
        calls["n"] += 1
        if calls["n"] == 17:
            raise KeyboardInterrupt
        return real(ds, idx)

    monkeypatch.setattr(data_mod, "collate_subset", interrupt)
    assert run(demo_root, tmp_path / "resumed", *args) == 130
    assert json.loads((tmp_path / "resumed" / "config.json").read_text())["metadata"]["step"] == 6
    monkeypatch.setattr(data_mod, "collate_subset", real)
    assert run(demo_root, tmp_path / "resumed", *args, "--resume") == 0
    a = load_checkpoint(tmp_path / "straight").state_dict()
    b = load_checkpoint(tmp_path / "resumed").state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert run(demo_root, tmp_path / "fresh", *args, "--resume") == 2  # nothing to resume: a clear error
    # --stop-at: a run split on purpose (a job time limit) saves at that step of the schedule and resumes the same
    assert run(demo_root, tmp_path / "split", *args, "--stop-at", "9") == 0
    assert json.loads((tmp_path / "split" / "config.json").read_text())["metadata"]["step"] == 9
    assert run(demo_root, tmp_path / "split", *args, "--resume") == 0
    c = load_checkpoint(tmp_path / "split").state_dict()
    assert all(torch.allclose(a[k], c[k], atol=1e-6) for k in a)
    with pytest.raises(SystemExit):  # past the schedule's end: refused
        train_mod.parse_args([*FAST, "--data", str(demo_root), "--out", "unused", "--steps", "4", "--stop-at", "5"])


def test_cameras_choose_what_feeds_the_model_and_init_weights_load_into_another_set(demo_root: Path,
                                                                                     tmp_path: Path, capsys):
    two = tmp_path / "two"
    assert run(demo_root, two, "--steps", "2") == 0
    assert load_checkpoint(two).cfg.cameras == ("external", "left_wrist")
    three = tmp_path / "three"  # the shared vision encoder reads a third camera from the 2-camera weights
    assert run(demo_root, three, "--steps", "2", "--init", str(two),
               "--cameras", "external", "left_wrist", "right_wrist") == 0
    model = load_checkpoint(three)
    assert model.cfg.cameras == ("external", "left_wrist", "right_wrist")
    imgs = {c: np.full((28, 28, 3), 90, np.uint8) for c in model.cfg.cameras}
    assert Planner(model).plan(Observation(imgs, np.zeros(16), "pick up the pepper")).waypoints is not None
    with pytest.raises(ValueError, match="right_wrist"):  # what it is fed must hold every camera it reads
        Planner(model).plan(Observation({c: imgs[c] for c in ("external", "left_wrist")}, np.zeros(16), "pick"))
    assert run(demo_root, tmp_path / "bad", "--steps", "1", "--cameras", "external", "top") == 2
    assert "--cameras external top" in capsys.readouterr().err


def test_a_suffix_run_starts_from_an_ngm_checkpoint_with_its_ngm_route_left_out(demo_root: Path, tmp_path: Path,
                                                                                 capsys):
    ngm = tmp_path / "ngm"
    assert run(demo_root, ngm, "--steps", "2", "--conditioning", "ngm") == 0
    capsys.readouterr()
    # without the flag the NGM route does not fit a suffix expert: refused, naming the keys
    assert run(demo_root, tmp_path / "bad", "--steps", "1", "--conditioning", "suffix", "--init", str(ngm)) == 2
    assert "unexpected" in (err := capsys.readouterr().err) and "expert.ngm" in err
    assert run(demo_root, tmp_path / "bad2", "--steps", "1", "--conditioning", "ngm", "--init", str(ngm),
               "--init-drop-ngm") == 2
    assert "it is for --conditioning suffix" in capsys.readouterr().err
    assert run(demo_root, tmp_path / "bad3", "--steps", "1", "--init-drop-ngm") == 2
    assert "--init-drop-ngm leaves the NGM route of --init out" in capsys.readouterr().err
    suffix = tmp_path / "suffix"
    assert run(demo_root, suffix, "--steps", "1", "--conditioning", "suffix", "--init", str(ngm),
               "--init-drop-ngm") == 0
    a, b = load_checkpoint(ngm), load_checkpoint(suffix)
    assert b.cfg.conditioning == "suffix" and not any(k.startswith("expert.ngm.") for k in b.state_dict())
    # everything else came from the NGM run: one warm-up step away from it, not a fresh init
    wa, wb = a.state_dict(), b.state_dict()
    assert set(wb) == {k for k in wa if not k.startswith(("expert.ngm.", "expert.null_"))}
    for k in ("expert.action_out.weight", "expert.blocks.0.self_attn.q_proj.weight"):
        assert torch.allclose(wa[k], wb[k], atol=1e-3), k
    fresh = random_init("tiny", "dual_arm", conditioning="suffix", seed=3)
    assert not torch.allclose(fresh.expert.action_out.weight, b.expert.action_out.weight, atol=1e-2)


def test_lora_trains_a_small_share_and_saves_merged_weights(demo_root: Path, tmp_path: Path, capsys):
    m = random_init("tiny", "dual_arm", conditioning="ngm")
    apply_lora(m, 4)
    n_train = sum(p.numel() for p in m.parameters() if p.requires_grad)
    assert 0 < n_train < 0.5 * sum(p.numel() for p in m.parameters())
    assert all(p.requires_grad for p in m.expert.ngm.parameters())  # the new route trains in full
    with torch.no_grad():
        for n, p in m.named_parameters():
            if "lora_B" in n:
                p.normal_(std=0.05)
    plain = random_init("tiny", "dual_arm", conditioning="ngm", seed=5)
    plain.load_state_dict(merged_state_dict(m))
    x = m.planner.prepare([Observation({c: np.full((28, 28, 3), 90, np.uint8) for c in ("external", "left_wrist")},
                                       np.zeros(16), "open the drawer")])
    with torch.no_grad():
        assert torch.allclose(m.planner.prefill(x).kv[-1][0], plain.planner.prefill(x).kv[-1][0], atol=1e-5)
    out = tmp_path / "lora"
    assert run(demo_root, out, "--steps", "3", "--lora-rank", "4") == 0
    assert "LoRA rank 4; trainable" in capsys.readouterr().out
    load_checkpoint(out)  # merged weights load into the plain model


def test_ddp_with_two_cpu_processes(demo_root: Path, tmp_path: Path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "wayvla_core.train", *FAST, "--data", str(demo_root), "--out", str(out), "--steps", "3",
           "--batch-planner", "4", "--batch-expert", "4"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)  # its own process group: a hang takes the workers down too
    try:
        stdout, stderr = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        pytest.fail(f"torchrun did not finish in 180 s:\n{stdout[-2000:]}\n{stderr[-3000:]}")
    res = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert "2 process(es)" in res.stdout and "2 replicas in sync" in res.stdout
    state = torch.load(out / "train_state.pt", weights_only=False)
    assert state["step"] == 3 and len(state["rng"]) == 2
    assert json.loads((out / "config.json").read_text())["metadata"]["world_size"] == 2
    load_checkpoint(out)


def test_init_from_an_openpi_layout_checkpoint(tmp_path: Path):
    """pi0.5 (openpi layout) -> planner + expert; exercised on tiny shapes written in openpi's key names."""
    from safetensors.torch import save_file

    from wayvla_core.models.expert import OPENPI_NAMES

    src = random_init("tiny", "dual_arm", conditioning="ngm", seed=3)
    P = "paligemma_with_expert.paligemma.model."
    back = {v: k for k, v in OPENPI_NAMES.items()}
    tensors = {}
    for k, v in src.state_dict().items():
        if k.startswith("planner.backbone."):
            tensors[P + "language_model." + k[len("planner.backbone."):]] = v
        elif k.startswith("planner.vision.vision_model."):
            tensors[P + "vision_tower.vision_model." + k[len("planner.vision.vision_model."):]] = v
        elif k.startswith("planner.vision.projector."):
            tensors[P + "multi_modal_projector.linear." + k[len("planner.vision.projector."):]] = v
        elif k.startswith("expert.") and k.split(".")[1] in back:
            head, _, rest = k[len("expert."):].partition(".")
            name = f"{back[head]}.{rest}"
            prefix = "" if head.startswith(("action_", "time_")) else "paligemma_with_expert.gemma_expert.model."
            tensors[prefix + name] = v
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp_path / "model.safetensors"))
    dst = random_init("tiny", "dual_arm", conditioning="ngm", seed=4)
    msg = init_from_pi05(dst, tmp_path)
    assert "openpi layout" in msg and "ngm" in msg
    a, b = src.state_dict(), dst.state_dict()
    for k in ("planner.backbone.layers.1.mlp.up_proj.weight", "planner.vision.projector.weight",
              "expert.blocks.0.self_attn.q_proj.weight", "expert.final_norm.dense.weight", "expert.time_in.weight"):
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a["expert.state_in.weight"], b["expert.state_in.weight"])  # ours: keeps its own init
    assert dst.expert.gate_offset.item() == 0.0 and dst.expert.blocks[0].input_layernorm.gate_offset == 0.0


def test_self_feed_trains_on_the_planners_own_blocks(demo_root: Path, tmp_path: Path, monkeypatch):
    """--self-feed-prob 1: every teacher-forced input is the planner's own greedy decoding of the window's prefix
    (the targets stay the demonstration's); validation stays teacher-forced."""
    from wayvla_core.models.planner import PlannerModel

    decoded, fed = [], []
    real_decode, real_loss = PlannerModel.decode, PlannerModel.loss

    def decode(self, x, decoder="block_ar", **kw):
        res = real_decode(self, x, decoder, **kw)
        decoded.append(res.raw_ids.clone())
        return res

    def loss(self, x, plan_ids, plan_pad, decoder, input_ids=None, return_hidden=False):
        fed.append((plan_ids.clone(), None if input_ids is None else input_ids.clone(), self.training))
        return real_loss(self, x, plan_ids, plan_pad, decoder, input_ids, return_hidden)

    monkeypatch.setattr(PlannerModel, "decode", decode)
    monkeypatch.setattr(PlannerModel, "loss", loss)
    assert run(demo_root, tmp_path / "ck", "--steps", "3", "--self-feed-prob", "1.0", "--val-every", "3") == 0
    train_calls = [f for f in fed if f[2]]
    assert len(train_calls) == 3 and len(decoded) == 3
    for (targets, inputs, _), own in zip(train_calls, decoded, strict=True):
        assert inputs is not None and torch.equal(inputs, own)
        assert not torch.equal(inputs, targets)  # an untrained planner does not decode the demonstrations
    val_calls = [(t, inp) for t, inp, training in fed if not training]
    assert val_calls and all(inp is None or torch.equal(inp, t) for t, inp in val_calls)  # validation: teacher-forced
    with pytest.raises(SystemExit):
        train_mod.parse_args([*FAST, "--data", str(demo_root), "--out", "unused", "--self-feed-prob", "1.5"])


def test_object_frames_feed_the_image_read_out_with_pre_grasp_frames(demo_root: Path, tmp_path: Path) -> None:
    """--object-frames N: N extra labelled frames per step (steps before the first grasp) through the image-token
    read-out, logged as obj_frames (and its yaw error); it trains, and needs the image-token read-out."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(demo_root, data, ignore=shutil.ignore_patterns(".wayvla_cache"))
    for k, ep in enumerate(sorted(p for p in data.iterdir() if (p / "episode.json").exists())):
        (ep / "objects.json").write_text(json.dumps({"initial_positions_m": {"a": [0.1 * k, -0.1, 0.02]},
                                                     "initial_yaw_rad": {"a": 0.7 * k}, "yaw_symmetry": {"a": 2}}))
    with pytest.raises(SystemExit):  # names pick the yaws to learn: without a yaw loss they would pick nothing
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-weight", "1",
                              "--object-yaw-names", "a"])
    assert run(data, tmp_path / "none", "--steps", "1", "--object-vision-weight", "1", "--object-yaw-weight", "1",
               "--object-yaw-names", "b") == 2  # no object is called b: no yaw would count, refused
    with pytest.raises(SystemExit):  # without the image-token read-out the frames would feed nothing
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-weight", "1",
                              "--object-frames", "8"])
    out = tmp_path / "ck"
    assert run(data, out, "--steps", "30", "--lr", "3e-3", "--warmup", "3", "--object-vision-weight", "1",
               "--object-yaw-weight", "1", "--object-yaw-names", "a", "--object-frames", "8") == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    frames = [r["obj_frames"] for r in log if "obj_frames" in r]
    assert len(frames) == 30 and np.mean(frames[-5:]) < 0.5 * np.mean(frames[:5])
    assert all("obj_frames_yaw" in r for r in log if "obj_frames" in r)
    assert not any(k.startswith("object_head.") for k in load_checkpoint(out).state_dict())


def test_init_stats_keeps_the_init_checkpoints_normalization(demo_root: Path, tmp_path: Path, capsys) -> None:
    """A fine-tune on data of another spread: recomputed statistics move every token bin under the learned
    weights; --init-stats keeps the init checkpoint's (the tokenizer's quantiles and NGM's sigma)."""
    from plans_synthetic import write_episode_bag  # on the path through conftest

    base = tmp_path / "base"
    assert run(demo_root, base, "--steps", "2") == 0
    other = tmp_path / "other"  # one of the demos and two new episodes: other quantiles
    other.mkdir()
    first = sorted(p for p in demo_root.iterdir() if p.is_dir())[0]
    (other / first.name).symlink_to(first)
    for seed in (5, 6):
        write_episode_bag(other, "pick", seed, n_steps=110)
    init = json.loads((base / "config.json").read_text())
    recomputed, kept = tmp_path / "recomputed", tmp_path / "kept"
    assert run(other, recomputed, "--steps", "1", "--init", str(base)) == 0
    assert run(other, kept, "--steps", "1", "--init", str(base), "--init-stats") == 0
    rec, keep = (json.loads((d / "config.json").read_text()) for d in (recomputed, kept))
    assert rec["norm_stats"] != init["norm_stats"]
    assert keep["norm_stats"] == init["norm_stats"]
    assert np.allclose(keep["sigma_delta"], init["sigma_delta"], rtol=1e-6)
    assert run(other, tmp_path / "bad", "--steps", "1", "--init-stats") == 2
    assert "--init-stats keeps the --init checkpoint's normalization" in capsys.readouterr().err


def write_pool(path: Path, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A wayvla-sim-layouts file of tiny-config frames: one object "a", a white square where it lies (a
    learnable read-out). -> (images, xy)."""
    from wayvla_core.data.layouts import save_layouts

    xy = np.random.default_rng(0).uniform(-0.3, 0.3, (n, 2))
    images = np.zeros((n, 28, 28, 3), np.uint8)
    for i, (x, y) in enumerate(xy):
        r, c = int((x + 0.3) / 0.6 * 24), int((y + 0.3) / 0.6 * 24)
        images[i, r:r + 4, c:c + 4] = 255
    objects = [json.dumps({"initial_positions_m": {"a": [float(x), float(y), 0.02]}}) for x, y in xy]
    save_layouts(path, images, ["pick"] * n, range(n), objects)
    return images, xy


def test_object_frames_pool_feeds_half_the_frames_and_logs_the_held_out_read_out(demo_root: Path,
                                                                                 tmp_path: Path) -> None:
    """--object-frames-pool: half of --object-frames' frames come from a wayvla-sim-layouts file (the layouts'
    own labels), every 50th layout is held out and its read-out error is logged at validation; a pool at another
    image size than the config's is refused with the size to write it at."""
    from wayvla_core.data.layouts import save_layouts

    data = labelled_copy(demo_root, tmp_path / "data")
    pool = tmp_path / "layouts.npz"
    images, xy = write_pool(pool)
    objects = [json.dumps({"initial_positions_m": {"a": [float(x), float(y), 0.02]}}) for x, y in xy]
    wrong = tmp_path / "layouts56.npz"
    save_layouts(wrong, np.zeros((2, 56, 56, 3), np.uint8), ["pick"] * 2, [0, 1], objects[:2])
    with pytest.raises(SystemExit):  # the pool is where --object-frames' frames come from
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-vision-weight", "1",
                              "--object-frames-pool", str(pool)])
    with pytest.raises(SystemExit):
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-vision-weight", "1",
                              "--object-frames", "8", "--object-frames-pool", str(tmp_path / "missing.npz")])
    cfg = train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--object-vision-weight", "1",
                                "--object-frames", "8", "--object-frames-pool", str(wrong)])
    with pytest.raises(ValueError, match="--size 28"):
        Data(cfg, model_config(cfg), show=False)
    cfg = cfg.with_(**{"data.pool": (pool,)})
    d = Data(cfg, model_config(cfg), show=False)
    assert len(d.pool["images"]) == 196 and len(d.pool_val["images"]) == 4  # layouts 0, 50, 100, 150 held out
    frames = d.object_frames(8, 0, 3, 0)
    from_pool = frames["images"].reshape(8, -1).max(1).values == 255
    assert from_pool.tolist() == [False] * 4 + [True] * 4
    for img, (x, y) in zip(frames["images"][4:].numpy(), frames["objects"][4:, 0, :2].numpy(), strict=True):
        r, c = int((x + 0.3) / 0.6 * 24), int((y + 0.3) / 0.6 * 24)
        assert img[r, c, 0] == 255 and img.sum() == 255 * 3 * 16
    out = tmp_path / "ck"
    assert run(data, out, "--steps", "40", "--lr", "3e-3", "--warmup", "3", "--object-vision-weight", "1",
               "--object-frames", "16", "--object-frames-pool", str(pool)) == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    val = [r["val_obj_frames"] for r in log if "val_obj_frames" in r]
    assert len(val) == 4 and val[-1] < val[0]


def test_vision_only_trains_the_encoder_and_freeze_vision_keeps_it(demo_root: Path, tmp_path: Path) -> None:
    """--vision-only: the image read-out alone on the labelled frames; the checkpoint holds --init's weights
    but the vision encoder's, and the held-out layouts' read-out error falls."""
    data = labelled_copy(demo_root, tmp_path / "data")
    pool = tmp_path / "layouts.npz"
    write_pool(pool)
    init = tmp_path / "init"
    assert run(data, init, "--steps", "2") == 0
    flags = ("--object-vision-weight", "1", "--object-frames", "32", "--object-frames-pool", str(pool))
    # without --init the rest keeps its random initialization (the multi-task recipe's first stage)
    train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--vision-only", *flags])
    with pytest.raises(SystemExit):  # the read-out's frames are what it trains on
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--vision-only",
                              "--object-vision-weight", "1"])
    out = tmp_path / "vis"
    assert run(data, out, "--steps", "40", "--lr", "3e-3", "--warmup", "3", "--vision-only", "--init", str(init),
               *flags) == 0
    before, after = load_checkpoint(init).state_dict(), load_checkpoint(out).state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("planner.vision.") for k in moved)
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert not any("ce" in r for r in log) and sum("obj_frames" in r for r in log) == 40
    val = [r["val_obj_frames"] for r in log if "val_obj_frames" in r]
    assert len(val) == 4 and val[-1] < 0.7 * val[0]
    assert (out / "losses.png").stat().st_size > 0
    frozen = tmp_path / "frozen"  # the next stage: the plan and flow losses on top of that encoder, kept as it is
    assert run(data, frozen, "--steps", "5", "--init", str(out), "--freeze-vision") == 0
    kept, tuned = load_checkpoint(out).state_dict(), load_checkpoint(frozen).state_dict()
    moved = {k for k in kept if not torch.equal(kept[k], tuned[k])}
    assert moved and not any(k.startswith("planner.vision.") for k in moved)
    with pytest.raises(SystemExit):  # a frozen encoder cannot learn the image read-out
        train_mod.parse_args([*FAST, "--data", str(data), "--out", "unused", "--init", str(out), "--freeze-vision",
                              *flags])


def test_bf16_autocast_trains_and_saves_float32_weights(demo_root: Path, tmp_path: Path) -> None:
    """--bf16 (mixed precision, for CUDA; CPU autocast runs the same code here): the losses are finite and fall,
    the weights and the saved checkpoint stay float32, and the run's config records it."""
    out = tmp_path / "bf16"
    assert run(demo_root, out, "--steps", "20", "--lr", "3e-3", "--warmup", "2", "--bf16") == 0
    tr = [r for r in map(json.loads, (out / "train_log.jsonl").read_text().splitlines()) if "ce" in r]
    assert len(tr) == 20 and all(np.isfinite(r["loss"]) for r in tr)
    assert np.mean([r["loss"] for r in tr[-4:]]) < np.mean([r["loss"] for r in tr[:4]])
    model = load_checkpoint(out)
    assert {p.dtype for p in model.parameters()} == {torch.float32}
    assert json.loads((out / "config.json").read_text())["metadata"]["train_config"]["bf16"] is True
    ref = tmp_path / "fp32"  # the same first step in float32: close to, but not, the bfloat16 loss
    assert run(demo_root, ref, "--steps", "1", "--lr", "3e-3", "--warmup", "2") == 0
    first32 = json.loads((ref / "train_log.jsonl").read_text().splitlines()[0])["loss"]
    assert tr[0]["loss"] != first32 and tr[0]["loss"] == pytest.approx(first32, rel=0.05)


def write_reset_plans(demo_root: Path, out: Path, size: int = 28) -> Path:
    """A ``--plans`` file of the synthetic demos' own first windows (their frames, state and first waypoints)."""
    from wayvla_core.data.dataset import DemoDataset
    from wayvla_core.data.layouts import save_plans
    from wayvla_core.data.windows import episode_waypoints, planner_window

    ds = DemoDataset(demo_root, image_size=size, cameras=("external", "left_wrist"), progress=False)
    p, M = ds.profile, ds.profile.max_blocks
    cols: dict[str, list] = {k: [] for k in ("images", "plan_images", "instructions", "objects", "states", "plan_q",
                                             "plan_gripper", "plan_duration", "plan_waypoints", "tasks", "seeds")}
    for k, ce in enumerate(ds.episodes):
        ep, frames = ce.episode, ds.frames[k]
        w, wps = planner_window(ep, p, frames, 0), episode_waypoints(ep, p, frames)
        cols["plan_images"].append(ce.images_at(0))
        cols["images"].append(ce.images_at(0)[0])
        cols["instructions"].append(ep.instruction)
        cols["objects"].append(json.dumps({"initial_positions_m": {}}))
        cols["states"].append(w.state)
        q, g, d = np.zeros((M, p.n_config)), np.zeros((M, p.n_gripper), bool), np.zeros(M, np.int64)
        for b, x in enumerate(wps[:M]):
            q[b], g[b], d[b] = x.q, x.gripper_closed, x.duration
        cols["plan_q"].append(q), cols["plan_gripper"].append(g), cols["plan_duration"].append(d)
        cols["plan_waypoints"].append(len(wps))
        cols["tasks"].append("pick"), cols["seeds"].append(k)
    save_plans(out, cameras=np.array(["external", "left_wrist"]), **{k: np.array(v) for k, v in cols.items()})
    return out


def test_reset_plans_are_extra_first_windows_and_a_mismatched_file_is_refused(demo_root: Path, tmp_path: Path,
                                                                              capsys):
    plans = write_reset_plans(demo_root, tmp_path / "plans.npz")
    cfg = train_mod.parse_args([*FAST, "--data", str(demo_root), "--out", "unused", "--first-window-frac", "0.5",
                                "--reset-plans", str(plans)])
    data = Data(cfg, model_config(cfg), show=False)
    n_demo = len(data.train["planner"]) - 3
    assert len(data.reset_plans) == 3 and set(range(n_demo, n_demo + 3)) <= set(data.first_windows)
    drawn = {i for step in range(20) for i in planner_batch(data, cfg, step, 0, 1)[:3]}
    assert drawn & set(range(n_demo, n_demo + 3)) and drawn - set(range(n_demo, n_demo + 3))  # both kinds
    first = data.planner[data.planner.index.index((0, 0))]  # episode 0's own first window, as the file holds it
    extra = data.train["planner"][n_demo]
    for key in ("images", "state_ids", "target_ids", "target_mask"):
        assert np.array_equal(first[key], extra[key]), key
    out = tmp_path / "ck"
    assert run(demo_root, out, "--steps", "2", "--first-window-frac", "0.5", "--reset-plans", str(plans)) == 0
    meta = json.loads((out / "config.json").read_text())["metadata"]
    assert meta["train_config"]["data"]["plan_pool"] == [str(plans)] and "first plans" in meta["data"]
    wrong = write_reset_plans(demo_root, tmp_path / "wrong.npz", size=16)
    capsys.readouterr()
    assert run(demo_root, tmp_path / "ck2", "--steps", "1", "--reset-plans", str(wrong)) == 2
    assert "wayvla-sim-layouts --plans --cameras external left_wrist --size 28" in capsys.readouterr().err
    assert run(demo_root, tmp_path / "ck3", "--steps", "1", "--reset-plans", str(tmp_path / "none.npz")) == 2
    assert "does not exist" in capsys.readouterr().err
