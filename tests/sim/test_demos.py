"""`wayvla-sim-demos` writes one MCAP bag per episode that reads back with rosbags: the robot's topics and
types, message counts that match the episode length and the declared rates, sim-time stamps, decodable
JPEG frames, episode.json, and an Episode the training loader accepts. Bad arguments are refused."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from wayvla_core.robots import dual_ar5_5 as robot
from wayvla_ros.convert import decode_jpeg
from wayvla_sim import demos
from wayvla_sim.sim import TASKS

ROOT = Path(__file__).resolve().parents[2]
CLI = ROOT / "install" / "wayvla_sim" / "bin" / "wayvla-sim-demos"
CAMERAS = ("external", "left_wrist", "right_wrist")
EXPECTED_TYPES = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/wayvla/joint_command": "sensor_msgs/msg/JointState",
    "/wayvla/instruction": "std_msgs/msg/String",
    **{f"/camera/{c}/image_raw/compressed": "sensor_msgs/msg/CompressedImage" for c in CAMERAS},
}


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demos")
    r = subprocess.run([str(CLI), "--task", "pepper_banana", "--episodes", "1", "--out", str(out),
                        "--seed-start", "3", "--image-size", "48", "--camera-rate", "5"],
                       env=dict(os.environ), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "episodes succeeded" in r.stdout
    return out / "pepper_banana_0003"


def test_bag_topics_types_counts_and_stamps(episode: Path) -> None:
    info = json.loads((episode / "episode.json").read_text())
    assert set(info) == {"task", "seed", "success", "instruction", "control_hz", "steps"}
    assert (info["task"], info["seed"], info["control_hz"]) == ("pepper_banana", 3, 30.0)
    assert isinstance(info["success"], bool) and info["instruction"] and info["steps"] > 30
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(episode) as reader:
        assert [f.suffix for f in episode.iterdir() if f.suffix in (".mcap", ".db3")] == [".mcap"]
        conns = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in conns.items()} == EXPECTED_TYPES
        duration = info["steps"] / 30.0  # simulated seconds the expert ran
        counts = {t: c.msgcount for t, c in conns.items()}
        assert counts["/wayvla/joint_command"] == info["steps"]
        assert counts["/wayvla/instruction"] == 1
        assert abs(counts["/joint_states"] - (100 * duration + 1)) <= 1
        for c in CAMERAS:
            assert abs(counts[f"/camera/{c}/image_raw/compressed"] - (5 * duration + 1)) <= 1
        last: dict[str, float] = {}
        for conn, t_ns, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/wayvla/instruction":
                assert msg.data == info["instruction"]
                continue
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            assert abs(stamp - t_ns * 1e-9) < 1e-6, "header stamp and bag time are the same sim time"
            assert stamp >= last.get(conn.topic, -1.0) and stamp <= duration + 1e-6
            last[conn.topic] = stamp
            if conn.msgtype == "sensor_msgs/msg/JointState":
                assert list(msg.name) == list(robot.ALL_JOINT_NAMES) and len(msg.position) == 16
                assert np.all(np.isfinite(msg.position))
                assert len(msg.velocity) == (16 if conn.topic == "/joint_states" else 0)
            else:
                rgb = decode_jpeg(msg.data)
                assert rgb.shape == (48, 48, 3) and "jpeg" in msg.format


def test_training_loader_reads_the_episode(episode: Path) -> None:
    from wayvla_core.data.episode import load_episode

    ep = load_episode(episode)
    info = json.loads((episode / "episode.json").read_text())
    assert ep.n_steps == info["steps"] and ep.instruction == info["instruction"] and ep.success == info["success"]
    assert set(ep.camera_names) == set(CAMERAS)
    lo, hi = robot.all_position_limits()
    assert np.all(ep.actions >= lo - 1e-9) and np.all(ep.actions <= hi + 1e-9)
    # The measured state follows the commands: grippers close at some point to grasp.
    assert ep.gripper_closed.any()


def test_cli_refuses_eval_seeds_existing_episodes_and_unknown_tasks(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    first_eval = min(TASKS["pepper_swap"].eval_seeds)
    assert demos.main(["--task", "pepper_swap", "--episodes", "3", "--out", str(tmp_path),
                       "--seed-start", str(first_eval - 1)]) == 2
    assert "evaluation seeds" in capsys.readouterr().err
    (tmp_path / "pepper_swap_0000").mkdir()
    assert demos.main(["--task", "pepper_swap", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert demos.main(["--task", "stack_cups", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "pepper_banana" in capsys.readouterr().err


def test_objects_json_holds_the_targets_initial_positions_and_annotate_backfills_it(episode: Path,
                                                                                      tmp_path: Path) -> None:
    """The auxiliary localization labels: the task's target objects where the reset put them; `--annotate`
    writes the same for an episode recorded without them, and the dataset reads them until the first grasp."""
    from wayvla_core.data.dataset import MAX_OBJECTS, DemoDataset, load_object_labels
    from wayvla_sim.sim import DualArmSim

    objects = json.loads((episode / "objects.json").read_text())
    written = objects["initial_positions_m"]
    sim = DualArmSim(image_size=16, cameras=())
    sim.reset("pepper_banana", 3)
    assert list(written) == list(sim.task.targets()) == ["pepper", "banana"]
    for name, pos in written.items():
        assert np.allclose(pos, sim.data.body(name).xpos, atol=1e-9)
    banana_yaw = sim.task.body_yaw(sim.data, "banana")
    assert objects["initial_yaw_rad"]["banana"] == pytest.approx(banana_yaw, abs=1e-9)
    assert objects["yaw_symmetry"] == {"pepper": 0, "banana": 2}  # the banana's grasp turns with it, modulo pi
    copy = tmp_path / "demos" / episode.name
    copy.parent.mkdir()
    shutil.copytree(episode, copy)
    (copy / "objects.json").unlink()
    assert demos.main(["--annotate", "--out", str(copy.parent)]) == 0
    assert json.loads((copy / "objects.json").read_text()) == objects
    # a file from before the yaws is rewritten with them; a current one is left alone
    (copy / "objects.json").write_text(json.dumps({"initial_positions_m": written}))
    assert demos.main(["--annotate", "--out", str(copy.parent)]) == 0
    assert json.loads((copy / "objects.json").read_text()) == objects
    stamp = (copy / "objects.json").stat().st_mtime_ns
    assert demos.main(["--annotate", "--out", str(copy.parent)]) == 0
    assert (copy / "objects.json").stat().st_mtime_ns == stamp
    labels, valid = load_object_labels(copy)
    assert valid.tolist() == [[True, False], [True, True]] + [[False, False]] * (MAX_OBJECTS - 2)
    assert np.allclose(labels[1, 2:], [np.cos(2 * banana_yaw), np.sin(2 * banana_yaw)], atol=1e-6)
    # the yaws to learn can be picked by name (wayvla-train --object-yaw-names): another name's yaw does not count
    assert load_object_labels(copy, ("banana",))[1][1].tolist() == [True, True]
    assert load_object_labels(copy, ("red_block",))[1][1].tolist() == [True, False]
    ds = DemoDataset(copy.parent, image_size=8, progress=False)
    first_grasp = ds.first_grasp[0]
    for j in range(len(ds)):
        ex = ds[j]
        assert ex["objects_valid"][:2, 0].tolist() == [ex["step"] < first_grasp] * 2
        assert np.allclose(ex["objects"][:2, :2], [written["pepper"][:2], written["banana"][:2]], atol=1e-6)
    assert 0 < first_grasp < ds.episodes[0].episode.n_steps



def test_arm_objects_name_the_object_each_arm_grasps_and_annotate_adds_them(episode: Path, tmp_path: Path) -> None:
    """objects.json's ``arm_objects`` (the labels of ``wayvla-train --object-order arm``): per arm, the target its
    gripper first closes on in the recorded commands, the same as the scripted expert's plan from the reset; on
    shelf_placement the left arm takes the named block whose compartment lies further left, wherever the block is.
    ``--annotate`` adds them to a file without them and keeps the rest of it as it was."""
    from wayvla_core.data.dataset import DemoDataset, object_labels
    from wayvla_core.profiles import get_profile
    from wayvla_sim.rollout import expert_objects
    from wayvla_sim.sim import DualArmSim

    objects = json.loads((episode / "objects.json").read_text())
    sim = DualArmSim(image_size=16, cameras=())
    sim.reset("pepper_banana", 3)
    assert objects["arm_objects"] == expert_objects(sim, "pepper_banana", get_profile("dual_arm"))
    assert set(objects["arm_objects"].values()) == {"pepper", "banana"}
    crossed = 0
    for seed in range(100, 106):
        sim.reset("shelf_placement", seed)
        layout, arms = sim.task.layout, expert_objects(sim, "shelf_placement", get_profile("dual_arm"))
        left, right = sorted(layout["active"], key=lambda c: -layout["cells"][c][1])  # +y is the left
        assert arms == {"left": f"{left}_block", "right": f"{right}_block"}, seed
        crossed += bool(sim.data.body(f"{left}_block").xpos[1] < sim.data.body(f"{right}_block").xpos[1])
    assert crossed  # some layouts have the left arm's block right of the other's: position alone does not decide
    copy = tmp_path / episode.name
    shutil.copytree(episode, copy)
    without = {k: v for k, v in objects.items() if k != "arm_objects"}
    (copy / "objects.json").write_text(json.dumps(without))
    assert demos.main(["--annotate", "--out", str(tmp_path)]) == 0
    assert json.loads((copy / "objects.json").read_text()) == objects
    # the plan read-out's labels in the arms' order, and a clear error where the file has no arm_objects
    swapped = dict(objects, arm_objects={"left": "banana", "right": "pepper"})
    labels, _ = object_labels(swapped, order="arm")
    assert np.allclose(labels[:2, :2], [objects["initial_positions_m"]["banana"][:2],
                                        objects["initial_positions_m"]["pepper"][:2]], atol=1e-6)
    with pytest.raises(ValueError, match="--annotate"):
        object_labels(without, order="arm")
    with pytest.raises(ValueError, match="initial_positions_m does not hold"):
        object_labels(dict(objects, arm_objects={"left": "red_block", "right": "pepper"}), order="arm")
    # what training reads (DemoDataset, as wayvla-train --object-order arm builds it), and the file named where
    # an episode lacks them
    (copy / "objects.json").write_text(json.dumps(swapped))
    ds = DemoDataset(tmp_path, image_size=8, progress=False, object_order="arm")
    assert np.allclose(ds.object_labels[0][0][:2, :2], labels[:2, :2])
    (copy / "objects.json").write_text(json.dumps(without))
    with pytest.raises(ValueError, match=f"{copy.name}.*arm_objects"):
        DemoDataset(tmp_path, image_size=8, progress=False, object_order="arm")

def test_takeover_demo_records_the_expert_from_where_the_policy_left_the_arms(tmp_path: Path) -> None:
    """`wayvla-sim-demos --takeover`: the policy runs first (here the oracle plans, interpolated, a policy that
    reaches a mid-approach state without closing a gripper), then the scripted expert is recorded from that state
    on: the bag starts there, not at the reset pose, the expert finishes the task from it, and episode.json says
    which policy ran and for how long."""
    from wayvla_core.data.episode import load_episode
    from wayvla_core.policy_spec import load_policy
    from wayvla_sim.rollout import EpisodeRunner, RolloutConfig
    from wayvla_sim.sim import DualArmSim

    planner, executor, _ = load_policy("random:tiny")
    cfg = RolloutConfig(image_size=48, planner="scripted", executor="interpolate")
    runner = EpisodeRunner(planner, executor, cfg, sim_cameras=CAMERAS)
    rec, res = demos.record_takeover_episode(runner, "random:tiny", "pepper_banana", 3, 40, tmp_path, camera_hz=5)
    assert res["handed_over"] and res["steps"] == 40 and not res["success"]
    assert rec is not None and rec.success and rec.takeover == {"policy": "random:tiny", "policy_steps": 40}
    path = demos.takeover_dir(tmp_path, "pepper_banana", 3, 40)
    assert path.name == "pepper_banana_0003_t040"
    info = json.loads((path / "episode.json").read_text())
    assert info["takeover"] == rec.takeover and info["steps"] == rec.steps
    ep = load_episode(path)
    assert ep.n_steps == rec.steps and set(ep.camera_names) == set(CAMERAS)
    home = DualArmSim(image_size=16, cameras=())
    home.reset("pepper_banana", 3)
    moved = np.abs(ep.state[0, :14] - home.joint_positions()[:14]).max()
    assert moved > 0.05, f"the takeover demo starts {moved:.3f} rad from the reset pose; it should start mid-approach"
    # the objects' labels are those at the takeover (still where the reset put them: nothing was grasped)
    objects = json.loads((path / "objects.json").read_text())["initial_positions_m"]
    for name, pos in objects.items():
        assert np.allclose(pos, home.data.body(name).xpos, atol=5e-3)
    # --annotate cannot rebuild a takeover's layout from its seed's reset, and leaves its file alone
    stamp = (path / "objects.json").stat().st_mtime_ns
    assert demos.main(["--annotate", "--out", str(tmp_path)]) == 0
    assert (path / "objects.json").stat().st_mtime_ns == stamp


def test_a_pepper_swap_takeover_is_handed_over_mid_carry(tmp_path: Path) -> None:
    """pepper_swap's expert carries on from the peppers held (scripted.RESUMES_HELD), so its takeovers are handed
    over after the grasps too, where the policy's placements go wrong; pepper_banana's stop at the first grasp."""
    from wayvla_core.data.episode import load_episode
    from wayvla_core.policy_spec import load_policy
    from wayvla_sim.rollout import EpisodeRunner, RolloutConfig

    planner, executor, _ = load_policy("random:tiny")
    cfg = RolloutConfig(image_size=48, planner="scripted", executor="interpolate")
    runner = EpisodeRunner(planner, executor, cfg, sim_cameras=CAMERAS)
    rec, res = demos.record_takeover_episode(runner, "random:tiny", "pepper_swap", 3, 150, tmp_path, camera_hz=5)
    assert res["handed_over"] and res["steps"] == 150, res
    ep = load_episode(demos.takeover_dir(tmp_path, "pepper_swap", 3, 150))
    assert ep.gripper_closed[0].all() and rec is not None and rec.success  # both held at the hand-over, then placed
    _, res = demos.record_takeover_episode(runner, "random:tiny", "pepper_banana", 3, 150, tmp_path, camera_hz=5)
    assert res["handed_over"] and res["steps"] < 150  # handed over as a gripper closes


def test_takeover_cli_refuses_bad_step_ranges_and_eval_seeds(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert demos.main(["--task", "pepper_banana", "--episodes", "1", "--out", str(tmp_path), "--takeover",
                       "random:tiny", "--takeover-steps", "5", "50"]) == 2
    assert "--takeover-steps needs 10 <= LO <= HI" in capsys.readouterr().err
    first_eval = min(TASKS["pepper_banana"].eval_seeds)
    assert demos.main(["--task", "pepper_banana", "--episodes", "1", "--out", str(tmp_path), "--takeover",
                       "random:tiny", "--seed-start", str(first_eval)]) == 2
    assert "evaluation seeds" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_place_detours_are_drawn_per_seed_and_recorded(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``--place-detours``: each episode's drawn offsets are in its episode.json (None for an arm that carried
    straight), and a bad argument is refused by the parser with what it expects."""
    from wayvla_sim.scripted import Detours

    out = tmp_path / "d"
    assert demos.main(["--task", "pepper_swap", "--episodes", "1", "--seed-start", "7001", "--out", str(out),
                 "--image-size", "32", "--camera-rate", "2", "--place-detours", "0.5:0.02:0.06"]) == 0
    info = json.loads((out / "pepper_swap_7001" / "episode.json").read_text())
    assert info["success"]
    want = [None if o is None else pytest.approx(o.tolist(), abs=1e-4) for o in Detours(0.5, 0.02, 0.06).draw(7001)]
    assert info["detours"] == want
    with pytest.raises(SystemExit):
        demos.main(["--task", "pepper_swap", "--episodes", "1", "--out", str(out), "--place-detours", "0.5:0.2"])
    assert "expected PROB:LO:HI" in capsys.readouterr().err


def test_a_detoured_demo_that_fails_is_recorded_plain(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A perturbed demo that ends in failure would teach the failure: its seed is recorded again without
    detours, and its episode.json says so (no offsets drawn for either arm)."""
    from wayvla_sim import scripted

    real = scripted.run_episode
    tries = []

    def failing_when_detoured(sim, task, seed, **kw):
        ok, steps = real(sim, task, seed, **kw)
        detoured = any(o is not None for o in (*kw["detours"], *kw["grasp_detours"]))
        tries.append(detoured)
        return ok and not detoured, steps

    monkeypatch.setattr(scripted, "run_episode", failing_when_detoured)
    out = tmp_path / "g"
    assert demos.main(["--task", "shelf_placement", "--episodes", "1", "--seed-start", "7000", "--out", str(out),
                       "--image-size", "32", "--camera-rate", "2", "--grasp-detours", "1:0.02:0.06"]) == 0
    info = json.loads((out / "shelf_placement_7000" / "episode.json").read_text())
    assert tries == [True, False] and info["success"] and info["grasp_detours"] == [None, None]
    assert sorted(p.name for p in out.iterdir()) == ["shelf_placement_7000"]


def test_grasp_detours_are_recorded_apart_from_place_detours(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``--grasp-detours``: the approaches' drawn offsets are in episode.json under their own key (no place
    detours written), and a bad argument names the flag."""
    from wayvla_sim.scripted import Detours

    out = tmp_path / "g"
    assert demos.main(["--task", "shelf_placement", "--episodes", "1", "--seed-start", "7000", "--out", str(out),
                       "--image-size", "32", "--camera-rate", "2", "--grasp-detours", "0.5:0.02:0.06"]) == 0
    info = json.loads((out / "shelf_placement_7000" / "episode.json").read_text())
    assert info["success"] and "detours" not in info
    want = Detours(0.5, 0.02, 0.06, "grasp").draw(7000)
    assert info["grasp_detours"] == [None if o is None else pytest.approx(o.tolist(), abs=1e-4) for o in want]
    assert any(o is not None for o in want)  # seed 7000 detours at least one arm: the test sees a detour
    with pytest.raises(SystemExit):
        demos.main(["--task", "shelf_placement", "--episodes", "1", "--out", str(out), "--grasp-detours", "1"])
    assert "--grasp-detours '1': expected PROB:LO:HI" in capsys.readouterr().err
