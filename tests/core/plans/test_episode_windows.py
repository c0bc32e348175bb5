"""Episode bags -> Episode; planner windows (episode end, ±1 shift) and expert segments; σ_Δ."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from plans_synthetic import NAMES, frame_color, synthetic_commands

from wayvla_core.data.episode import Episode, find_episodes, load_episode
from wayvla_core.data.windows import (
    episode_waypoint_frames,
    episode_waypoints,
    expert_segment,
    expert_segments,
    planner_window,
    planner_windows,
    sigma_delta,
    valid_shifts,
)
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer

P = get_profile("dual_arm")


def test_load_episode_bag(episode_bag: Path):
    ep = load_episode(episode_bag)
    cmds = synthetic_commands(90, 0)
    assert (ep.task, ep.seed, ep.instruction) == ("pick", 0, "pick up the pepper")
    assert (ep.control_hz, ep.success) == (30.0, True)
    assert ep.joint_names == tuple(NAMES) and ep.n_steps == 90
    np.testing.assert_allclose(ep.actions, cmds)  # commands in profile order
    np.testing.assert_allclose(np.diff(ep.stamps), 1 / 30, atol=1e-6)
    # Latest 100 Hz joint state at or before each command (written in reverse joint order, matched by name).
    t0 = 100.0
    for k in (0, 7, 45, 89):
        tick = int(np.floor((k / 30 + 1e-3) * 100 + 1e-9))
        step = min(max(int(np.floor(tick / 100 * 30)) - 1, 0), 89)
        np.testing.assert_allclose(ep.state[k], cmds[step] + 1e-3, err_msg=f"step {k}")
    np.testing.assert_array_equal(ep.gripper_closed[:, 0], np.arange(90) >= 30)
    np.testing.assert_array_equal(ep.gripper_closed[:, 1], np.arange(90) >= 45)
    assert ep.camera_names == ("external", "left_wrist", "right_wrist")
    for cam_i, cam in enumerate(ep.camera_names):
        # 10 Hz images: the latest at or before command k (at t0 + k/30 + 1 ms) is number floor(...)
        expect = np.floor((np.arange(90) / 30 + 1e-3 - 1e-4 * cam_i) * 10 + 1e-9).astype(int)
        np.testing.assert_array_equal(ep.image_index[cam], expect)
        rgb = cv2.imdecode(np.frombuffer(ep.jpeg[cam][ep.image_index[cam][40]], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_allclose(rgb.reshape(-1, 3).mean(0), frame_color(expect[40]), atol=3)
    assert t0 == pytest.approx(ep.stamps[0] - 1e-3)


def test_find_and_bad_paths(demo_dir: Path, tmp_path: Path):
    assert [p.name for p in find_episodes(demo_dir)] == ["pick_0000", "swap_0001"]
    with pytest.raises(FileNotFoundError, match="metadata.yaml"):
        load_episode(tmp_path)
    with pytest.raises(ValueError, match="no images for cameras"):
        load_episode(demo_dir / "pick_0000", cameras=("top",))


def make_episode(gaps: list[int], seed: int = 0) -> Episode:
    """An episode whose commanded configuration is piecewise linear with corners after each gap."""
    rng = np.random.default_rng(seed)
    N = sum(gaps)
    corners = np.concatenate([[0], np.cumsum(gaps)])  # traj frames
    vals = rng.uniform(-1, 1, size=(len(corners), 14))
    traj = np.stack([np.interp(np.arange(N + 1), corners, vals[:, j]) for j in range(14)], axis=1)
    widths = np.full((N, 2), 0.085)
    actions = np.concatenate([traj[1:], widths], axis=1)
    state = np.concatenate([traj[:-1], widths], axis=1)  # measured = previous command
    return Episode(path=Path("/nonexistent/ep_0000"), task="t", seed=0, instruction="do it", control_hz=30.0,
                   success=True, joint_names=P.joint_names, stamps=np.arange(N) / 30, state=state, actions=actions,
                   gripper_closed=P.gripper_closed(widths))


def test_waypoints_of_episode_follow_the_frame_convention():
    gaps = [5, 9, 32, 3, 12, 7, 4, 8, 6, 10]
    ep = make_episode(gaps)
    frames = episode_waypoint_frames(ep, P, eta=1e-9)
    np.testing.assert_array_equal(np.diff(np.concatenate([[0], frames])), gaps)
    wps = episode_waypoints(ep, P, frames)
    assert [w.duration for w in wps] == gaps and sum(gaps) == ep.n_steps
    for w, e in zip(wps, frames, strict=True):
        np.testing.assert_array_equal(w.q, ep.actions[e - 1, :14])  # the segment's last command


def test_planner_windows_and_episode_end():
    gaps = [5, 9, 32, 3, 12, 7, 4, 8, 6, 10]  # K = 10 waypoints, M = 7
    ep = make_episode(gaps)
    frames = episode_waypoint_frames(ep, P, eta=1e-9)
    wins = planner_windows(ep, P, frames)
    assert len(wins) == 10 and [w.step for w in wins] == list(np.concatenate([[0], frames[:-1]]))
    for i, w in enumerate(wins):
        left = 10 - i
        assert w.ends == (left <= 6)
        assert len(w.targets) == (7 if left >= 7 else left)
        assert len(w.targets) + w.ends <= P.max_blocks
        assert [t.duration for t in w.targets] == gaps[i : i + len(w.targets)]
        np.testing.assert_array_equal(w.state, ep.state[w.step])
    tok = WaypointTokenizer(P, NormStats.from_data(ep.actions), vocab_size=1000)
    last = wins[-1]  # one target, then the end block
    ids = tok.encode_plan(last.targets, last.ends)
    assert len(ids) == 2 * P.block_len and ids[-1] == tok.duration_ids[0]
    out, ends = tok.decode_plan(ids)
    assert ends and len(out) == 1 and out[0].duration == 10
    assert not wins[3].ends and len(wins[3].targets) == 7  # exactly M left: no room for the end block
    assert wins[4].ends and len(wins[4].targets) == 6


def test_shifted_windows_adjust_only_the_first_duration():
    gaps = [5, 1, 32, 3, 12]
    ep = make_episode(gaps)
    frames = episode_waypoint_frames(ep, P, eta=1e-9)
    assert valid_shifts(frames, 0, ep.n_steps) == [0, 1]  # no frame -1
    assert valid_shifts(frames, 1, ep.n_steps) == [-1, 0]  # d0 = 1 cannot shrink to 0
    base = planner_window(ep, P, frames, 2)
    minus, plus = planner_window(ep, P, frames, 2, -1), planner_window(ep, P, frames, 2, +1)
    assert (minus.step, base.step, plus.step) == (5, 6, 7)
    assert [t.duration for t in minus.targets] == [33, 3, 12]
    assert [t.duration for t in plus.targets] == [31, 3, 12]
    for w in (minus, plus):
        np.testing.assert_array_equal(w.targets[0].q, base.targets[0].q)  # the target stays fixed
        np.testing.assert_array_equal(w.state, ep.state[w.step])
    tok = WaypointTokenizer(P, NormStats.from_data(ep.actions), vocab_size=1000)
    ids = tok.encode_plan(minus.targets, minus.ends, allow_33_first=True)
    assert ids[P.block_len - 1] == tok.duration_ids[33]
    assert tok.decode_plan(ids)[0][0].duration == 32  # a decoded 33 clamps to D
    with pytest.raises(ValueError, match="1..32"):
        tok.encode_plan(minus.targets, minus.ends)
    with pytest.raises(ValueError, match="shift -1 is not valid"):
        planner_window(ep, P, frames, 0, -1)


def test_expert_segments_and_episode_end_padding():
    gaps = [5, 9, 32, 3, 12]
    ep = make_episode(gaps)
    frames = episode_waypoint_frames(ep, P, eta=1e-9)
    segs = expert_segments(ep, P, frames)
    assert [s.step for s in segs] == [0, 5, 14, 46, 49]
    for s in segs:
        d = s.waypoint.duration
        assert s.actions.shape == (32, 16) and s.action_mask.shape == (32,)
        np.testing.assert_array_equal(s.start_state, ep.state[s.step])
        np.testing.assert_array_equal(s.actions[d - 1, :14], s.waypoint.q)  # the d-th action reaches q
        valid = min(32, ep.n_steps - s.step)
        assert s.action_mask.sum() == valid and s.action_mask[:valid].all()
        np.testing.assert_array_equal(s.actions[:valid], ep.actions[s.step : s.step + valid])
    last = expert_segment(ep, P, frames, 4)  # 12 steps left: 20 padded entries repeat the final action
    np.testing.assert_array_equal(last.actions[12:], np.repeat(ep.actions[-1:], 20, axis=0))


def test_sigma_delta_formula():
    ep = make_episode([5, 9, 32, 3, 12, 7, 4, 8])
    frames = episode_waypoint_frames(ep, P, eta=1e-9)
    segs = expert_segments(ep, P, frames)
    stats = NormStats.from_data(ep.actions)
    sig = sigma_delta(segs, stats)
    st = NormStats(stats.q01[:14], stats.q99[:14])
    delta = np.stack([st.normalize(s.waypoint.q) - st.normalize(s.start_state[:14]) for s in segs])
    mad = np.median(np.abs(delta - np.median(delta, 0)), 0)
    np.testing.assert_allclose(sig, np.maximum(np.maximum(1.4826 * mad, 0.25 * delta.std(0)), 1e-3))
    assert sig.shape == (14,) and np.all(sig >= 1e-3)
    for s in segs:  # a constant dimension hits the floor
        s.start_state[3] = s.waypoint.q[3] = 0.0
    assert sigma_delta(segs, stats)[3] == 1e-3
    with pytest.raises(ValueError, match="at least one"):
        sigma_delta([], stats)


def test_loads_bags_written_by_the_sim_bridge_writer(tmp_path: Path):
    """The sim bridge's EpisodeBagWriter (what wayvla-sim-demos records) reads back step for step."""
    from wayvla_sim.bagio import EpisodeBagWriter, EpisodeInfo, write_episode_json

    path = tmp_path / "pepper_swap_0007"
    cmds = synthetic_commands(40, 7)
    with EpisodeBagWriter(path, NAMES) as w:
        w.write_instruction(0.0, "swap the peppers")
        for k in range(40):
            t = k / 30
            w.write_joint_state(t, cmds[max(k - 1, 0)], np.zeros(16))
            if k % 3 == 0:
                w.write_image(t, "external", np.full((24, 32, 3), (k * 5) % 250, np.uint8))
            w.write_command(t + 1e-4, cmds[k])
    write_episode_json(path, EpisodeInfo("pepper_swap", 7, True, "swap the peppers", 30.0, 40))
    ep = load_episode(path)
    assert (ep.task, ep.seed, ep.instruction, ep.n_steps) == ("pepper_swap", 7, "swap the peppers", 40)
    np.testing.assert_allclose(ep.actions, cmds)
    np.testing.assert_allclose(ep.state[5], cmds[4])
    assert ep.camera_names == ("external",) and ep.image_index["external"][7] == 2
