"""A torch Dataset of planner windows or expert segments over a directory of demonstration bags.

Episodes are read once (``load_episode``), their JPEG frames decoded (cv2) and resized to ``image_size``, and the
result cached under ``cache_dir`` (default ``<root>/.wayvla_cache``) per episode, keyed by the bag files' mtimes,
the image size and the cameras: ``meta.json``, ``arrays.npz`` (state, actions, gripper, image indices) and one
``images_<camera>.npy`` per camera, memory-mapped at training time. A second epoch, or a second dataset over the
same directory, never re-reads or re-decodes a bag. Frame conventions: ``wayvla_core.data.windows``.

Example dicts (numpy arrays; ``collate`` stacks them into torch tensors, strings into lists):

    common:   kind ("planner" | "expert"), episode (str), step (int, observation step),
              images (n_cam, H, W, 3) uint8 RGB in ``camera_names`` order, instruction (str),
              state (action_dim,) float32 measured at ``step``, state_ids (block_len,) int64: the state block
              (duration code 33) of the planner prefix
    planner:  target_ids (M, block_len) int64: target blocks, the d = 0 end block included, rows past
              ``target_mask`` are 0; target_mask (M,) bool; n_waypoints (int, executable targets);
              ends (bool); shift (int, -1 / 0 / +1)
    expert:   waypoint_q (n_config,) float32; waypoint_gripper (n_gripper,) float32 (1 = closed);
              duration (int, d_i); actions (D, action_dim) float32 from s_i = step; action_mask (D,) bool
              (False past the episode end); state is s_i
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from wayvla_core.data.episode import OBJECTS_FILE, Episode, find_episodes, load_episode
from wayvla_core.data.windows import (
    PlannerWindow,
    episode_waypoint_frames,
    expert_segment,
    expert_segments,
    planner_window,
    sigma_delta,
    valid_shifts,
    window_targets,
)
from wayvla_core.images import resize_area
from wayvla_core.profiles import RobotProfile, get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer
from wayvla_core.types import Waypoint

CACHE_VERSION = 1
KINDS = ("planner", "expert")
MAX_OBJECTS = 6  # read-out slots: shelf_placement's layouts label 3 blocks and 3 compartments


def first_grasp_step(ep: Episode) -> int:
    """The first step at which any gripper is commanded closed (n_steps if none is)."""
    closed = np.asarray(ep.gripper_closed).reshape(ep.n_steps, -1).any(axis=1)
    return int(np.argmax(closed)) if closed.any() else ep.n_steps


def object_labels(objects: dict, yaw_names: tuple[str, ...] | None = None,
                  order: str = "task") -> tuple[np.ndarray, np.ndarray]:
    """One layout's target objects (an ``objects.json`` dict) in the task's order, or with ``order="arm"`` per
    arm, left then right (its ``arm_objects``: the object the scripted expert gives each arm): (MAX_OBJECTS, 4)
    labels [x, y (m), cos n*yaw, sin n*yaw] (n: the object's yaw symmetry, the yaw modulo the turns that look
    alike to the gripper) and (MAX_OBJECTS, 2) validity [position, yaw] (no yaw where n is 0, the dict predates
    yaws, or the object is not among ``yaw_names`` when that is given). Raises ValueError on a malformed dict."""
    labels, valid = np.zeros((MAX_OBJECTS, 4), np.float32), np.zeros((MAX_OBJECTS, 2), bool)
    if order == "arm":
        arms = objects.get("arm_objects") if isinstance(objects, dict) else None
        if not isinstance(arms, dict) or any(not isinstance(arms.get(a), str) for a in ("left", "right")):
            raise ValueError(f"the arm order needs 'arm_objects': {{'left': name, 'right': name}} (got {arms!r}); "
                             "add it with `wayvla-sim-demos --annotate --out DIR`")
        positions = objects.get("initial_positions_m", {})
        missing = [arms[a] for a in ("left", "right") if arms[a] not in positions]
        if missing:
            raise ValueError(f"arm_objects names {missing}, which initial_positions_m does not hold")
        objects = dict(objects, initial_positions_m={arms[a]: positions[arms[a]] for a in ("left", "right")})
    elif order != "task":
        raise ValueError(f"order must be 'task' or 'arm', got {order!r}")
    try:
        yaws, sym = objects.get("initial_yaw_rad", {}), objects.get("yaw_symmetry", {})
        for i, (name, v) in enumerate(list(objects["initial_positions_m"].items())[:MAX_OBJECTS]):
            labels[i, :2], valid[i, 0] = np.asarray(v, np.float32)[:2], True
            n = int(sym.get(name, 0))
            if n > 0 and name in yaws and (yaw_names is None or name in yaw_names):
                labels[i, 2:] = np.cos(n * float(yaws[name])), np.sin(n * float(yaws[name]))
                valid[i, 1] = True
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as e:
        raise ValueError(f"expected {{'initial_positions_m': {{name: [x, y, z]}}, 'initial_yaw_rad': "
                         f"{{name: yaw}}, 'yaw_symmetry': {{name: n}}}} ({e!r})") from None
    return labels, valid


def load_object_labels(bag: Path, yaw_names: tuple[str, ...] | None = None,
                       order: str = "task") -> tuple[np.ndarray, np.ndarray]:
    """An episode's ``object_labels`` from its objects.json (none valid without the file)."""
    f = bag / OBJECTS_FILE
    if not f.exists():
        return np.zeros((MAX_OBJECTS, 4), np.float32), np.zeros((MAX_OBJECTS, 2), bool)
    try:
        return object_labels(json.loads(f.read_text()), yaw_names, order)
    except ValueError as e:
        raise ValueError(f"{f}: {e}") from None


def _cache_key(bag: Path, hw: tuple[int, int], cameras: tuple[str, ...] | None) -> str:
    files = sorted(p for p in bag.iterdir() if p.is_file() and p.name != OBJECTS_FILE)  # labels, not cached data
    stamp = ";".join(f"{p.name}:{p.stat().st_mtime_ns}:{p.stat().st_size}" for p in files)
    raw = f"v{CACHE_VERSION}|{bag.resolve()}|{stamp}|{hw[0]}x{hw[1]}|{cameras}"
    return hashlib.sha1(raw.encode()).hexdigest()[:16]


def decode_resize(jpeg: bytes, hw: tuple[int, int]) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("an image in the bag is not a decodable JPEG/PNG")
    if bgr.shape[:2] != hw:
        bgr = resize_area(bgr, hw)
    return np.ascontiguousarray(bgr[..., ::-1])


class CachedEpisode:
    """An episode's arrays plus memory-mapped decoded images, from the cache (building it when missing/stale)."""

    def __init__(self, bag: Path, profile: RobotProfile, cache_dir: Path, hw: tuple[int, int],
                 cameras: tuple[str, ...] | None):
        self.bag = bag
        self.dir = cache_dir / f"{bag.name}-{_cache_key(bag, hw, cameras)}"
        self.built = False
        if not (self.dir / "meta.json").exists():
            self._build(profile, hw, cameras)
            self.built = True
        meta = json.loads((self.dir / "meta.json").read_text())
        arr = np.load(self.dir / "arrays.npz")
        self.camera_names = tuple(meta["camera_names"])
        self.episode = Episode(
            path=bag, task=meta["task"], seed=meta["seed"], instruction=meta["instruction"],
            control_hz=meta["control_hz"], success=meta["success"], joint_names=tuple(meta["joint_names"]),
            stamps=arr["stamps"], state=arr["state"], actions=arr["actions"], gripper_closed=arr["gripper_closed"],
            camera_names=self.camera_names, image_index={c: arr[f"image_index_{c}"] for c in self.camera_names},
        )
        self.images = {c: np.load(self.dir / f"images_{c}.npy", mmap_mode="r") for c in self.camera_names}

    def _build(self, profile: RobotProfile, hw: tuple[int, int], cameras: tuple[str, ...] | None) -> None:
        ep = load_episode(self.bag, profile, cameras)
        if not ep.camera_names:
            raise ValueError(f"{self.bag}: the episode has no camera images")
        tmp = self.dir.with_name(self.dir.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for cam in ep.camera_names:
            frames = np.stack([decode_resize(b, hw) for b in ep.jpeg[cam]])
            np.save(tmp / f"images_{cam}.npy", frames)
        np.savez(tmp / "arrays.npz", stamps=ep.stamps, state=ep.state, actions=ep.actions,
                 gripper_closed=ep.gripper_closed, **{f"image_index_{c}": ep.image_index[c] for c in ep.camera_names})
        meta = {"task": ep.task, "seed": ep.seed, "instruction": ep.instruction, "control_hz": ep.control_hz,
                "success": ep.success, "joint_names": list(ep.joint_names), "camera_names": list(ep.camera_names),
                "bag": str(self.bag.resolve()), "config": f"{hw}|{cameras}"}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        for old in self.dir.parent.glob(f"{self.bag.name}-*/meta.json"):  # stale versions (the bag changed)
            if old.parent == self.dir or ".tmp" in old.parent.name:
                continue  # this very version (a concurrent builder's), or a copy still being written (ours too)
            try:
                m = json.loads(old.read_text())
            except (OSError, ValueError):
                continue  # another process is removing or writing it
            if m.get("bag") == meta["bag"] and m.get("config") == meta["config"]:
                shutil.rmtree(old.parent, ignore_errors=True)
        try:
            os.replace(tmp, self.dir)
        except OSError:
            # Several training processes (DDP ranks, side-by-side runs) may build the same episode at once:
            # the first complete copy wins, the others drop theirs.
            shutil.rmtree(tmp, ignore_errors=True)
            if not (self.dir / "meta.json").exists():
                raise

    def images_at(self, step: int) -> np.ndarray:
        """(n_cam, H, W, 3) uint8: the latest image per camera at or before ``step``."""
        return np.stack([self.images[c][self.episode.image_index[c][step]] for c in self.camera_names])


def norm_stats_from_episodes(episodes: list[Episode]) -> NormStats:
    """Quantile statistics over the action vector (config + gripper widths) of commands and measured states."""
    return NormStats.from_data(np.concatenate([np.concatenate([e.actions, e.state]) for e in episodes]))


class DemoDataset(Dataset):
    """Planner windows (``kind="planner"``) or expert segments (``kind="expert"``), one per waypoint boundary."""

    def __init__(
        self,
        root: Path | str,
        profile: RobotProfile | str = "dual_arm",
        kind: str = "planner",
        image_size: int | tuple[int, int] = 224,
        cameras: tuple[str, ...] | None = None,
        cache_dir: Path | str | None = None,
        tokenizer: WaypointTokenizer | None = None,
        vocab_size: int = 257152,
        shift_prob: float = 0.0,
        state_noise_prob: float = 0.0,
        state_noise_bins: int = 0,
        plan_noise_prob: float = 0.0,
        plan_noise_bins: int = 0,
        seed: int = 0,
        eta: float | None = None,
        progress: bool = True,
        object_yaw_names: tuple[str, ...] | None = None,
        episodes: list[Path] | None = None,
        object_order: str = "task",
    ):
        """``episodes``: the episode bags to read (default: every one directly under ``root``); ``object_order``:
        the object labels' order (``object_labels``)."""
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if not 0.0 <= shift_prob <= 1.0:
            raise ValueError(f"shift_prob must be in [0, 1], got {shift_prob}")
        if not 0.0 <= plan_noise_prob <= 1.0 or plan_noise_bins < 0:
            raise ValueError(f"plan noise needs a probability in [0, 1] and bins >= 0, got {plan_noise_prob}, "
                             f"{plan_noise_bins}")
        if not 0.0 <= state_noise_prob <= 1.0 or state_noise_bins < 0:
            raise ValueError(f"state noise needs a probability in [0, 1] and bins >= 0, got {state_noise_prob}, "
                             f"{state_noise_bins}")
        self.root = Path(root)
        self.profile = get_profile(profile) if isinstance(profile, str) else profile
        self.kind = kind
        self.hw = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.root / ".wayvla_cache"
        self.shift_prob, self.seed, self.epoch = shift_prob, seed, 0
        self.state_noise_prob, self.state_noise_bins = float(state_noise_prob), int(state_noise_bins)
        self.plan_noise_prob, self.plan_noise_bins = float(plan_noise_prob), int(plan_noise_bins)
        bags = find_episodes(self.root) if episodes is None else [Path(b) for b in episodes]
        if not bags:
            raise FileNotFoundError(f"no episode bags (directories with metadata.yaml) under {self.root}")
        it = tqdm(bags, desc="episodes", disable=not progress or len(bags) < 2)
        self.episodes = [CachedEpisode(b, self.profile, self.cache_dir, self.hw, cameras) for b in it]
        cams = {e.camera_names for e in self.episodes}
        if len(cams) != 1:
            raise ValueError(f"episodes under {self.root} have different cameras: {sorted(cams)}")
        self.camera_names = cams.pop()
        self.frames = [episode_waypoint_frames(e.episode, self.profile, eta) for e in self.episodes]
        # object labels hold until the first grasp (the objects have not moved yet)
        self.object_labels = [load_object_labels(e.bag, object_yaw_names, object_order) for e in self.episodes]
        self.first_grasp = [first_grasp_step(e.episode) for e in self.episodes]
        self.index = [(k, i) for k, f in enumerate(self.frames) for i in range(len(f))]
        # Quantile stats over the whole action vector (the expert normalizes actions with them); the tokenizer
        # bins only the configuration part. A given tokenizer keeps its own (checkpointed) statistics.
        self.action_stats = norm_stats_from_episodes([e.episode for e in self.episodes])
        self.tokenizer = tokenizer or WaypointTokenizer(self.profile, self.action_stats, vocab_size=vocab_size)
        self._sigma: np.ndarray | None = None

    @property
    def stats(self) -> NormStats:
        """The tokenizer's configuration statistics (n_config,)."""
        return self.tokenizer.stats

    @property
    def sigma_delta(self) -> np.ndarray:
        """σ_Δ (n_config,) over every expert segment of the dataset, normalized units (windows.sigma_delta)."""
        if self._sigma is None:
            segs = [s for e, f in zip(self.episodes, self.frames, strict=True)
                    for s in expert_segments(e.episode, self.profile, f)]
            self._sigma = sigma_delta(segs, self.stats, self.profile.n_config)
        return self._sigma

    def set_epoch(self, epoch: int) -> None:
        """Reseeds the ±1 shift choice (deterministic per (seed, epoch, index))."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def _shift(self, idx: int, frames: np.ndarray, i: int, n_steps: int) -> int:
        if self.shift_prob == 0.0:
            return 0
        rng = np.random.default_rng((self.seed, self.epoch, idx))
        options = [s for s in valid_shifts(frames, i, n_steps) if s != 0]
        if not options or rng.random() >= self.shift_prob:
            return 0
        return int(rng.choice(options))

    def _state_noise(self, idx: int) -> np.ndarray | None:
        """Per-joint bin offsets for a planner window's state block, or None (deterministic per seed, epoch, idx).

        The state block is where the planner takes the shortcut: on the expert's trajectory the arm's own
        configuration already says where the object is (it is on its way there), so the images were never
        needed except at the start, and a state off that trajectory was never seen. With the state perturbed and
        the targets kept, the object must come from the images, and the targets say how to get back."""
        if self.state_noise_prob == 0.0 or self.state_noise_bins == 0:
            return None
        rng = np.random.default_rng((self.seed, self.epoch, idx, 7))
        if rng.random() >= self.state_noise_prob:
            return None
        k = self.state_noise_bins
        return rng.integers(-k, k + 1, size=self.profile.n_config)

    def _plan_inputs(self, idx: int, blocks: np.ndarray, n_blocks: int) -> np.ndarray:
        """The teacher-forced inputs: the target blocks, each with probability ``plan_noise_prob`` with its value
        bins moved by up to ``plan_noise_bins``. Exact previous waypoints were a shortcut: their values told
        the planner which demonstration it was in, so it learned to continue them instead of looking at the
        images, and its own (inexact) waypoints then led it to one layout-blind plan for every scene."""
        inp = blocks.copy()
        if self.plan_noise_prob == 0.0 or self.plan_noise_bins == 0:
            return inp
        rng = np.random.default_rng((self.seed, self.epoch, idx, 13))
        tok, n = self.tokenizer, self.profile.n_config
        k = self.plan_noise_bins
        for b in range(n_blocks):
            if rng.random() < self.plan_noise_prob and inp[b, 0] == tok.WP_ID:
                vals = inp[b, 1 : 1 + n] - tok.base
                if np.all((vals >= 0) & (vals < tok.n_bins)):
                    inp[b, 1 : 1 + n] = tok.base + np.clip(vals + rng.integers(-k, k + 1, size=n), 0, tok.n_bins - 1)
        return inp

    def __getitem__(self, idx: int) -> dict:
        k, i = self.index[idx]
        ce, frames, p, tok = self.episodes[k], self.frames[k], self.profile, self.tokenizer
        ep = ce.episode
        if self.kind == "planner":
            w = planner_window(ep, p, frames, i, self._shift(idx, frames, i, ep.n_steps))
            labels, valid = self.object_labels[k]
            return self.planner_example(idx, ep.name, w, ce.images_at(w.step), ep.instruction, labels,
                                        valid & (w.step < self.first_grasp[k]))  # labels hold until the grasp
        s = expert_segment(ep, p, frames, i)
        return {
            "kind": "expert", "episode": ep.name, "step": s.step, "images": ce.images_at(s.step),
            "instruction": ep.instruction, "state": s.start_state.astype(np.float32),
            "gripper_closed": s.gripper_closed_now.astype(bool),
            "state_ids": np.asarray(tok.state_block(s.start_state, s.gripper_closed_now), dtype=np.int64),
            "waypoint_q": s.waypoint.q.astype(np.float32),
            "waypoint_gripper": s.waypoint.gripper_closed.astype(np.float32),
            "duration": s.waypoint.duration, "actions": s.actions.astype(np.float32), "action_mask": s.action_mask,
        }


    def planner_example(self, idx: int, name: str, w: PlannerWindow, images: np.ndarray, instruction: str,
                        objects: np.ndarray, objects_valid: np.ndarray) -> dict:
        """A planner window as the example dict (the module docstring), with this dataset's tokenizer and its
        state and plan noise drawn for ``idx``."""
        p, tok = self.profile, self.tokenizer
        seen = w.state
        noise = self._state_noise(idx)
        if noise is not None:
            bins = np.clip(tok.encode_values(w.state[: p.n_config]) + noise, 0, tok.n_bins - 1)
            seen = np.concatenate([tok.decode_values(bins), w.state[p.n_config :]])
        blocks = np.zeros((p.max_blocks, p.block_len), dtype=np.int64)
        ids = np.asarray(tok.encode_plan(w.targets, w.ends, allow_33_first=True), dtype=np.int64)
        n_blocks = len(ids) // p.block_len
        blocks[:n_blocks] = ids.reshape(n_blocks, p.block_len)
        return {
            "kind": "planner", "episode": name, "step": w.step, "images": images, "instruction": instruction,
            "state": w.state.astype(np.float32), "gripper_closed": w.gripper_closed.astype(bool),
            "state_ids": np.asarray(tok.state_block(seen, w.gripper_closed), dtype=np.int64),
            "target_ids": blocks, "target_mask": np.arange(p.max_blocks) < n_blocks,
            "input_ids": self._plan_inputs(idx, blocks, n_blocks),
            "objects": objects, "objects_valid": objects_valid,  # [K, 4], [K, 2]
            "n_waypoints": len(w.targets), "ends": w.ends, "shift": w.shift,
        }


class ResetPlans(Dataset):
    """First planner windows of ``wayvla-sim-layouts --plans`` files: per layout the window a demo of that seed
    starts with (the model's cameras at the reset, the instruction, the reset state, the scripted expert's plan),
    as the example dicts of ``demos`` (a planner ``DemoDataset``: its tokenizer, object order and noise; the
    episode name ``plans:<task>_<seed>``). Cheap layouts, so that the first plan is learned on many."""

    def __init__(self, paths: list[Path] | tuple[Path, ...], demos: DemoDataset, object_yaw_names=None,
                 object_order: str = "task"):
        from wayvla_core.data.layouts import load_plans

        if demos.kind != "planner":
            raise ValueError("ResetPlans builds planner windows: pass the planner DemoDataset")
        self.demos, p = demos, demos.profile
        self.files = [load_plans(f) for f in paths]
        for f, path in zip(self.files, paths, strict=True):
            cams, hw = tuple(str(c) for c in f["cameras"]), tuple(f["plan_images"].shape[2:4])
            if cams != tuple(demos.camera_names) or hw != tuple(demos.hw):
                raise ValueError(f"{path} holds cameras {cams} at {hw[0]} px; the model is fed {demos.camera_names} "
                                 f"at {demos.hw[0]} px: write it again with `wayvla-sim-layouts --plans --cameras "
                                 f"{' '.join(demos.camera_names)} --size {demos.hw[0]}`")
            if f["states"].shape[1] != p.action_dim or f["plan_q"].shape[1:] != (p.max_blocks, p.n_config):
                raise ValueError(f"{path}: states / plans are not the {p.name} robot's ({f['states'].shape[1]}, "
                                 f"{f['plan_q'].shape[1:]})")
        self.index = [(j, i) for j, f in enumerate(self.files) for i in range(len(f["seeds"]))]
        self.labels = []
        for j, i in self.index:
            f = self.files[j]
            try:
                self.labels.append(object_labels(json.loads(str(f["objects"][i])), object_yaw_names, object_order))
            except ValueError as e:
                raise ValueError(f"{paths[j]}, layout {i} ({f['tasks'][i]} seed {f['seeds'][i]}): {e}") from None

    def __len__(self) -> int:
        return len(self.index)

    def window(self, idx: int) -> PlannerWindow:
        """The layout's first window (boundary 0, no shift), as ``planner_window`` makes a demo's."""
        j, i = self.index[idx]
        f, p = self.files[j], self.demos.profile
        stored = [Waypoint(f["plan_q"][i, b].copy(), f["plan_gripper"][i, b].copy(), int(f["plan_duration"][i, b]))
                  for b in range(p.max_blocks)]  # the plan's first max_blocks waypoints
        targets, ends = window_targets(stored, p.max_blocks, int(f["plan_waypoints"][i]))
        state = f["states"][i]
        return PlannerWindow(step=0, boundary=0, shift=0, state=state.copy(),
                             gripper_closed=p.gripper_closed(state[p.n_config:]), targets=targets, ends=ends)

    def __getitem__(self, idx: int) -> dict:
        j, i = self.index[idx]
        f = self.files[j]
        labels, valid = self.labels[idx]
        return self.demos.planner_example(len(self.demos) + idx, f"plans:{f['tasks'][i]}_{int(f['seeds'][i]):04d}",
                                          self.window(idx), f["plan_images"][i], str(f["instructions"][i]),
                                          labels, valid)


def collate(batch: list[dict]) -> dict:
    """Stack a list of examples of one kind: arrays -> tensors (B, ...), numbers/bools -> (B,), strings -> lists."""
    if not batch:
        raise ValueError("collate got an empty batch")
    kinds = {b["kind"] for b in batch}
    if len(kinds) != 1:
        raise ValueError(f"collate needs examples of one kind, got {sorted(kinds)}; use one loader per kind")
    out: dict = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        if isinstance(vals[0], np.ndarray):
            out[key] = torch.from_numpy(np.stack(vals))
        elif isinstance(vals[0], bool | np.bool_):
            out[key] = torch.tensor(vals, dtype=torch.bool)
        elif isinstance(vals[0], int | np.integer):
            out[key] = torch.tensor(vals, dtype=torch.int64)
        elif isinstance(vals[0], str) and key != "kind":
            out[key] = vals
        else:
            out[key] = vals[0] if key == "kind" else vals
    return out
