"""DemoDataset over synthetic bags: example keys and shapes, the on-disk cache, collate, shifts."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from plans_synthetic import frame_color

import wayvla_core.data.dataset as dsmod
from wayvla_core.data.dataset import DemoDataset, collate
from wayvla_core.data.windows import valid_shifts
from wayvla_core.profiles import get_profile

P = get_profile("dual_arm")


def test_planner_examples(demo_dir: Path):
    ds = DemoDataset(demo_dir, kind="planner", image_size=(24, 32), vocab_size=1000, progress=False)
    assert len(ds) == sum(len(f) for f in ds.frames) and ds.camera_names == ("external", "left_wrist", "right_wrist")
    tok = ds.tokenizer
    for idx in range(len(ds)):
        ex = ds[idx]
        assert ex["images"].shape == (3, 24, 32, 3) and ex["images"].dtype == np.uint8
        assert ex["instruction"] == "pick up the pepper" and ex["state"].shape == (16,)
        assert ex["state_ids"].shape == (19,) and ex["state_ids"][-1] == tok.duration_ids[33]
        assert ex["target_ids"].shape == (7, 19) and ex["target_mask"].sum() == ex["n_waypoints"] + ex["ends"]
        wps, ends = tok.decode_plan(ex["target_ids"][ex["target_mask"]].reshape(-1))
        assert ends == ex["ends"] and len(wps) == ex["n_waypoints"]
    # The observation image is the latest 10 Hz frame at or before the step (frame colour identifies it).
    ex = ds[3]
    k = int(np.floor((ex["step"] / 30 + 1e-3) * 10 + 1e-9))
    np.testing.assert_allclose(ex["images"][0].reshape(-1, 3).mean(0), frame_color(k), atol=3)
    last_of_first_episode = len(ds.frames[0]) - 1
    assert ds[last_of_first_episode]["ends"] and ds[last_of_first_episode]["n_waypoints"] == 1


def test_expert_examples_and_sigma(demo_dir: Path):
    ds = DemoDataset(demo_dir, kind="expert", image_size=16, vocab_size=1000, progress=False)
    ex = ds[1]
    assert ex["actions"].shape == (32, 16) and ex["actions"].dtype == np.float32
    assert ex["waypoint_q"].shape == (14,) and ex["waypoint_gripper"].shape == (2,)
    np.testing.assert_allclose(ex["actions"][ex["duration"] - 1, :14], ex["waypoint_q"])
    assert ds.sigma_delta.shape == (14,) and np.all(ds.sigma_delta >= 1e-3)
    assert ds.action_stats.dim == 16 and ds.stats.dim == 14
    np.testing.assert_array_equal(ds.stats.q99, ds.action_stats.q99[:14])
    b = collate([ds[i] for i in range(4)])
    assert b["kind"] == "expert" and b["images"].shape == (4, 3, 16, 16, 3) and b["images"].dtype == torch.uint8
    assert b["duration"].dtype == torch.int64 and b["action_mask"].dtype == torch.bool
    assert b["instruction"] == ["pick up the pepper"] * 4
    loader = torch.utils.data.DataLoader(ds, batch_size=5, collate_fn=collate)
    assert next(iter(loader))["actions"].shape == (5, 32, 16)
    with pytest.raises(ValueError, match="one kind"):
        collate([ds[0], DemoDataset(demo_dir, kind="planner", image_size=16, progress=False)[0]])


def test_cache_is_reused_and_invalidated(demo_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    cache = tmp_path / "cache"
    ds1 = DemoDataset(demo_dir, image_size=16, cache_dir=cache, progress=False)
    assert all(e.built for e in ds1.episodes)
    first = ds1[5]

    def no_reading(*a, **k):
        raise AssertionError("the cache should have made reading the bag unnecessary")

    monkeypatch.setattr(dsmod, "load_episode", no_reading)
    ds2 = DemoDataset(demo_dir, image_size=16, cache_dir=cache, progress=False)
    assert not any(e.built for e in ds2.episodes)
    again = ds2[5]
    for key in ("images", "state", "state_ids", "target_ids"):
        np.testing.assert_array_equal(first[key], again[key])
    monkeypatch.undo()
    # A changed bag (newer mtime) is re-read; its stale cache entry is replaced.
    mcap = next((demo_dir / "pick_0000").glob("*.mcap"))
    st = mcap.stat()
    os.utime(mcap, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    ds3 = DemoDataset(demo_dir, image_size=16, cache_dir=cache, progress=False)
    assert [e.built for e in ds3.episodes] == [True, False]
    assert len(list(cache.glob("pick_0000-*"))) == 1


def test_shift_augmentation_is_deterministic(demo_dir: Path):
    ds = DemoDataset(demo_dir, image_size=8, shift_prob=1.0, seed=3, progress=False)
    shifts = [ds[i]["shift"] for i in range(len(ds))]
    assert {-1, 1} <= set(shifts)
    for idx, sh in enumerate(shifts):  # with shift_prob 1 a window is unshifted only where no shift is valid
        k, i = ds.index[idx]
        assert sh != 0 or valid_shifts(ds.frames[k], i, ds.episodes[k].episode.n_steps) == [0]
    assert shifts == [ds[i]["shift"] for i in range(len(ds))]
    for idx in range(len(ds)):
        k, i = ds.index[idx]
        bounds = np.concatenate([[0], ds.frames[k]])
        ex = ds[idx]
        assert ex["step"] == bounds[i] + ex["shift"]
        d0 = ds.tokenizer.decode_block(ex["target_ids"][0])
        if d0 is not None:
            assert d0.duration == min(bounds[i + 1] - bounds[i] - ex["shift"], 32)
    ds.set_epoch(1)
    assert [ds[i]["shift"] for i in range(len(ds))] != shifts or len(ds) < 4


def test_bad_dataset_arguments(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="no episode bags"):
        DemoDataset(tmp_path)
    with pytest.raises(ValueError, match="kind must be one of"):
        DemoDataset(tmp_path, kind="both")


def _build_cache(args: tuple[str, str]) -> list[int]:
    demo_dir, cache = args
    ds = DemoDataset(demo_dir, image_size=16, cache_dir=cache, progress=False)
    return [int(ds[i]["target_ids"].sum()) for i in range(len(ds))]


def test_concurrent_processes_build_one_cache(demo_dir: Path, tmp_path: Path):
    """Side-by-side training runs (or DDP ranks) on the same data build the cache at once: all of them load,
    they get the same examples, and one copy per episode remains."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    cache = str(tmp_path / "cache")
    with ProcessPoolExecutor(4, mp_context=get_context("spawn")) as pool:
        results = list(pool.map(_build_cache, [(str(demo_dir), cache)] * 4))
    assert all(r == results[0] for r in results) and results[0]
    assert sorted(p.name.split("-")[0] for p in Path(cache).iterdir()) == ["pick_0000", "swap_0001"]
    assert not any(".tmp" in p.name for p in Path(cache).iterdir())


def test_a_complete_cache_entry_is_never_removed_under_a_reader(demo_dir: Path, tmp_path: Path):
    """A process that finishes building an episode another process has built meanwhile keeps the existing copy
    (which that process may be memory-mapping) and drops its own."""
    ds = DemoDataset(demo_dir, image_size=16, cache_dir=tmp_path / "cache", progress=False)
    ep = ds.episodes[0]
    (ep.dir / "in_use").write_text("mapped by another process")
    ep._build(P, (16, 16), None)  # as if our existence check ran just before the other process's rename
    assert (ep.dir / "in_use").exists()
    assert sorted(p.name for p in (tmp_path / "cache").iterdir() if p.name.startswith("pick")) == [ep.dir.name]


def test_another_builders_in_progress_copy_is_not_taken_for_a_stale_version(demo_dir: Path, tmp_path: Path):
    """A builder's clean-up of stale versions leaves alone the half-written copy of the same episode that a
    concurrent process is building (removing it crashed that process's rename: side-by-side `make policy`)."""
    ds = DemoDataset(demo_dir, image_size=16, cache_dir=tmp_path / "cache", progress=False)
    ep = ds.episodes[0]
    other = ep.dir.with_name(ep.dir.name + ".tmp999999")  # another process, meta.json written, not yet renamed
    shutil.copytree(ep.dir, other)
    shutil.rmtree(ep.dir)
    ep._build(P, (16, 16), None)
    assert other.is_dir() and (other / "meta.json").exists()
    assert (ep.dir / "meta.json").exists()


def test_state_noise_perturbs_only_the_state_block_within_its_bins(demo_dir: Path):
    clean = DemoDataset(demo_dir, image_size=8, seed=3, progress=False)
    noisy = DemoDataset(demo_dir, image_size=8, seed=3, state_noise_prob=1.0, state_noise_bins=5, progress=False,
                        tokenizer=clean.tokenizer)
    p, tok = clean.profile, clean.tokenizer
    values = slice(1, 1 + p.n_config)
    moved = 0
    for idx in range(len(clean)):
        a, b = clean[idx], noisy[idx]
        assert np.array_equal(a["target_ids"], b["target_ids"]) and np.array_equal(a["state"], b["state"])
        assert np.array_equal(a["state_ids"][values.stop:], b["state_ids"][values.stop:])  # grippers, duration code
        off = b["state_ids"][values] - a["state_ids"][values]
        assert np.all(np.abs(off) <= 5) and np.all((b["state_ids"][values] >= tok.base)
                                                    & (b["state_ids"][values] < tok.base + tok.n_bins))
        moved += int(np.any(off != 0))
    assert moved >= len(clean) - 1
    assert all(np.array_equal(noisy[i]["state_ids"], noisy[i]["state_ids"]) for i in range(len(noisy)))  # seeded
    with pytest.raises(ValueError, match="state noise"):
        DemoDataset(demo_dir, image_size=8, state_noise_prob=1.5, progress=False)


def test_plan_noise_perturbs_the_teacher_forced_inputs_not_the_targets(demo_dir: Path):
    clean = DemoDataset(demo_dir, image_size=8, seed=3, progress=False)
    noisy = DemoDataset(demo_dir, image_size=8, seed=3, plan_noise_prob=1.0, plan_noise_bins=4, progress=False,
                        tokenizer=clean.tokenizer)
    tok, n = clean.tokenizer, clean.profile.n_config
    changed = 0
    for idx in range(len(clean)):
        a, b = clean[idx], noisy[idx]
        assert np.array_equal(a["input_ids"], a["target_ids"])  # no noise: the inputs are the targets
        assert np.array_equal(a["target_ids"], b["target_ids"]) and np.array_equal(a["state_ids"], b["state_ids"])
        diff = b["input_ids"].astype(int) - b["target_ids"].astype(int)
        assert np.all(diff[:, 0] == 0) and np.all(diff[:, 1 + n :] == 0)  # markers, grippers, durations kept
        assert np.all(np.abs(diff) <= 4)
        vals = b["input_ids"][:, 1 : 1 + n]
        wp = b["target_ids"][:, 0] == tok.WP_ID
        assert np.all((vals[wp] >= tok.base) & (vals[wp] < tok.base + tok.n_bins))
        changed += int(np.any(diff != 0))
    assert changed >= len(clean) - 1
    with pytest.raises(ValueError, match="plan noise"):
        DemoDataset(demo_dir, image_size=8, plan_noise_bins=-1, progress=False)
