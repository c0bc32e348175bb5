"""Robot model: MuJoCo and pinocchio agree, limits hold under out-of-range commands, bad commands are refused."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from wayvla_core.robots import dual_ar5_5 as robot
from wayvla_sim.kinematics import DualArmKinematics, top_down_pose
from wayvla_sim.model import scene_xml
from wayvla_sim.sim import TASKS, DualArmSim


@pytest.fixture(scope="module")
def sim() -> DualArmSim:
    return DualArmSim(image_size=64)


def test_description_shapes_and_names():
    lo, hi = robot.position_limits()
    assert len(robot.JOINT_NAMES) == 14 and robot.JOINT_NAMES[0] == "left_joint_1"
    assert robot.JOINT_NAMES[-1] == "right_joint_7"
    for arr in (lo, hi, robot.velocity_limits(), robot.acceleration_limits(), robot.jerk_limits()):
        assert arr.shape == (14,) and np.all(np.isfinite(arr))
    assert np.all(lo < hi) and np.all(robot.velocity_limits() > 0)
    assert [j.axis for j in robot.AR5_5_JOINTS] == [(0, 0, 1), (0, 1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1),
                                                    (0, 1, 0), (1, 0, 0)]


def test_mujoco_and_pinocchio_tcp_poses_agree_within_1mm():
    m = mujoco.MjModel.from_xml_string(scene_xml())
    d = mujoco.MjData(m)
    kin = DualArmKinematics()
    adr = [m.joint(n).qposadr[0] for n in robot.JOINT_NAMES]
    lo, hi = robot.position_limits()
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = rng.uniform(lo, hi)
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        for side in robot.ARM_SIDES:
            T = kin.fk(q, side)
            site = d.site(f"{side}_tcp")
            assert np.linalg.norm(T.translation - site.xpos) < 1e-3
            R_err = T.rotation.T @ site.xmat.reshape(3, 3)
            assert np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)) < 1e-3  # rad


def test_ik_reaches_reachable_top_down_targets():
    kin = DualArmKinematics()
    home = robot.home_configuration()[:14]
    for side, y in (("left", 0.1), ("right", -0.1)):
        target = top_down_pose((-0.1, y, 0.05), np.pi / 2)
        q, err = kin.ik(side, target, home, home)
        assert err < 1e-3
        lo, hi = robot.position_limits()
        assert np.all(q >= lo) and np.all(q <= hi)
        assert np.linalg.norm(kin.fk(q, side).translation - target.translation) < 1e-3


def test_joint_limits_hold_under_commands_beyond_them(sim):
    sim.reset("pepper_banana", 0)
    lo, hi = robot.all_position_limits()
    cmd = robot.home_configuration()
    # far beyond the ranges, on joints whose end stops keep the arm clear of the table
    cmd[[0, 4, 5, 6, 7, 9, 13]] = [5.0, 5.0, 5.0, -5.0, -5.0, 5.0, 5.0]
    cmd[14:] = [0.5, -0.3]  # gripper widths beyond 0..0.085
    assert sim.set_command(cmd) == 9
    for _ in range(60):  # 2 s at 30 Hz
        sim.step(sim.steps_per_control)
        q = sim.joint_positions()
        # MuJoCo end stops are stiff but soft (solreflimit 4 ms): a joint slammed into its stop at full speed
        # overshoots ~0.01 rad before settling on the limit
        assert np.all(q >= lo - 0.02) and np.all(q <= hi + 0.02), q
    # the servos went to the clamped targets
    np.testing.assert_allclose(sim.joint_positions()[[0, 5, 6, 7]], [hi[0], hi[5], lo[6], lo[7]], atol=0.02)
    np.testing.assert_allclose(sim.joint_positions()[14:], [robot.GRIPPER_STROKE_M, 0.0], atol=2e-3)


def test_commands_are_tracked_and_gripper_width_is_the_joint_value(sim):
    sim.reset("pepper_swap", 3)
    target = robot.home_configuration()
    target[[0, 7]] += [0.3, -0.3]
    target[14:] = [0.04, 0.02]
    assert sim.set_command(target) == 0
    sim.step(int(1.5 / sim.dt))
    np.testing.assert_allclose(sim.joint_positions(), target, atol=5e-3)
    assert np.abs(sim.joint_velocities()).max() < 0.05
    assert sim.joint_names == list(robot.JOINT_NAMES) + ["left_gripper", "right_gripper"]
    assert round((1 / 30) / sim.dt) == sim.steps_per_control == 20


def test_bad_commands_and_tasks_are_refused(sim):
    with pytest.raises(ValueError, match="16 entries"):
        sim.set_command(np.zeros(14))
    bad = robot.home_configuration()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="non-finite.*left_joint_4"):
        sim.set_command(bad)
    with pytest.raises(ValueError, match="known tasks: " + ", ".join(TASKS)):
        sim.reset("stack_cups", 0)
    with pytest.raises(ValueError, match="unknown camera"):
        sim.render("top")


def test_reset_is_deterministic_per_seed(sim):
    sim.reset("shelf_placement", 7)
    a = sim.data.qpos.copy()
    sim.reset("pepper_banana", 7)
    sim.reset("shelf_placement", 7)
    np.testing.assert_array_equal(a, sim.data.qpos)
    sim.reset("shelf_placement", 8)
    assert not np.allclose(a, sim.data.qpos)


def test_cameras_render_the_scene(sim):
    sim.reset("pepper_banana", 0)
    for cam in ("external", "left_wrist", "right_wrist"):
        img = sim.render(cam)
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert img.std() > 5  # not a blank frame
