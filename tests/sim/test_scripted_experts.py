"""The scripted experts solve a few evaluation seeds per task, physically (objects are carried in a grasp), with
jerk-limited 30 Hz commands inside the robot's limits. (The 50-seed rate is bench/scripted_experts.py.)"""

from __future__ import annotations

import numpy as np
import pytest

from wayvla_core.robots import dual_ar5_5 as robot
from wayvla_sim.scripted import ScriptedExpert, run_episode
from wayvla_sim.sim import TASKS, DualArmSim

OBJECTS = {"pepper_banana": ("pepper", "banana"), "pepper_swap": ("red_pepper", "green_pepper"),
           "shelf_placement": None}


@pytest.fixture(scope="module")
def sim() -> DualArmSim:
    return DualArmSim(image_size=64, cameras=())


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_solves_seeds_with_physical_grasps(sim, task):
    for seed in TASKS[task]().eval_seeds[:2]:
        cmds, held_high, reached, closest = [], set(), {}, {}

        def on_step(i, cmd, cmds=cmds, held_high=held_high, reached=reached, closest=closest):
            assert i == len(cmds) and cmd.shape == (16,)
            cmds.append(cmd.copy())
            t, m, d = sim.task, sim.model, sim.data
            names = OBJECTS[task] or [f"{c}_block" for c in t.layout["active"]]
            assert sorted(t.targets()) == sorted(names)
            if i == 0:  # nothing is grasped or in place at the start
                assert not any(sim.stages().values()), sim.stages()
            for n in names:
                if t.held(m, d, n) and d.body(n).xpos[2] > 0.12:
                    held_high.add(n)
            for k, v in sim.stages().items():
                reached[k] = reached.get(k, False) or v
            for k, v in sim.tcp_distances().items():
                closest[k] = min(closest.get(k, np.inf), v)

        ok, steps = run_episode(sim, task, seed, on_step=on_step)
        assert ok, f"{task} seed {seed} failed after {steps} steps"
        # the eval's progress diagnostics see what happened: every object grasped, at its target and let go there
        assert all(reached.values()) and len(reached) == 6, reached
        assert all(v < 0.05 for v in closest.values()), closest  # a TCP came within 5 cm of each object
        assert steps == len(cmds) <= sim.task.step_budget
        assert len(held_high) == 2  # both objects were lifted while touching the pads: carried by friction
        C = np.array(cmds)
        lo, hi = robot.all_position_limits()
        assert np.all(C >= lo) and np.all(C <= hi)
        dq = np.diff(C[:, :14], axis=0) * 30.0  # rad/s between control steps
        assert np.all(np.abs(dq) <= robot.velocity_limits() * 1.01)
        # both arms move
        assert np.ptp(C[:, :7], axis=0).max() > 0.2 and np.ptp(C[:, 7:14], axis=0).max() > 0.2


def test_expert_next_command_api(sim):
    sim.reset("pepper_banana", 1000)
    ex = ScriptedExpert(sim, "pepper_banana")
    first = ex.next_command(0)
    np.testing.assert_allclose(first[:14], robot.home_configuration()[:14], atol=1e-3)
    with pytest.raises(ValueError, match="consecutive"):
        ex.next_command(5)
    n = 1
    while ex.next_command(n) is not None:
        n += 1
    assert 100 < n < sim.task.step_budget
    with pytest.raises(ValueError, match="no scripted expert"):
        ScriptedExpert(sim, "juggling")


def test_a_pick_that_starts_low_corrects_at_its_height_instead_of_rising_back() -> None:
    """Takeover demos start where a policy left the arm, often below the pre-grasp height: the expert's recovery
    moves there (no lower than MIN_CLEARANCE above the grasp) rather than back up to the pre-grasp pose, which a
    policy trained on it would learn as hovering. From the reset pose (high above) the keys are the usual."""
    from wayvla_sim.scripted import MIN_CLEARANCE, PRE_GRASP, pick_place

    obj, place = np.array([0.4, 0.2, 0.04]), np.array([0.1, 0.4, 0.05])
    usual = pick_place("left", obj, 0.0, 1e-3, 0.04, place, None, np.pi, 0.07)
    assert usual[0].pos[2] == pytest.approx(0.04 + PRE_GRASP)
    high = pick_place("left", obj, 0.0, 1e-3, 0.04, place, None, np.pi, 0.07, tcp_z=0.39)
    assert [k.pos.tolist() for k in high] == [k.pos.tolist() for k in usual]
    low = pick_place("left", obj, 0.0, 1e-3, 0.04, place, None, np.pi, 0.07, tcp_z=0.11)
    assert low[0].pos.tolist() == pytest.approx([0.4, 0.2, 0.11]) and low[1].pos[2] == pytest.approx(0.04)
    too_low = pick_place("left", obj, 0.0, 1e-3, 0.04, place, None, np.pi, 0.07, tcp_z=0.045)
    assert too_low[0].pos[2] == pytest.approx(0.04 + MIN_CLEARANCE)


def _disturbed_carry(sim, seed: int, offset: np.ndarray) -> None:
    """pepper_swap's expert until both peppers are lifted, then the left arm (holding its pepper) moved by
    ``offset`` at carry height: the state a policy leaves behind mid-carry."""
    from wayvla_sim.scripted import kinematics

    sim.reset("pepper_swap", seed)
    expert = ScriptedExpert(sim, "pepper_swap")
    for step in range(2000):
        cmd = expert.next_command(step)
        sim.set_command(cmd)
        sim.step(sim.steps_per_control)
        lifted = [sim.tcp_pose(s)[0][2] > 0.15 for s in robot.ARM_SIDES]
        if np.all(cmd[14:] < 0.01) and all(lifted):
            break
    kin, q = kinematics(), sim.command()
    target = kin.fk(q[:14], "left")
    target.translation = target.translation + offset
    q_new, err = kin.ik("left", target, q[:14], robot.home_configuration()[:14])
    assert err < 2e-3
    for a in np.linspace(0.0, 1.0, 40):  # slowly, so that the pepper stays in the gripper
        sim.set_command(np.concatenate([(1 - a) * q[:14] + a * q_new[:14], q[14:]]))
        sim.step(sim.steps_per_control)


def test_a_swap_taken_over_mid_carry_is_finished_from_what_the_arms_hold(sim) -> None:
    """Takeover demos of pepper_swap start after the grasps (scripted.RESUMES_HELD): the expert carries on from the
    peppers the arms hold, wherever the policy left them, and places both; a pepper let go off its target plate
    is no state the demos show recovering from: a PlanError, so no takeover demo is kept."""
    from wayvla_sim.scripted import PlanError, holding, run_from_here

    seed = TASKS["pepper_swap"]().eval_seeds[0]
    _disturbed_carry(sim, seed, np.array([0.05, -0.04, 0.0]))
    lay = sim.task.layout
    left_obj = "red_pepper" if lay["red_start"] == "left_plate" else "green_pepper"
    assert holding(sim, "left", left_obj, sim.command()[14:])
    ok, steps = run_from_here(sim, "pepper_swap")
    assert ok and steps > 30, (ok, steps, sim.stages())

    _disturbed_carry(sim, seed, np.array([0.0, 0.0, 0.0]))
    sim.set_command(np.concatenate([sim.command()[:14], [robot.GRIPPER_STROKE_M, 0.0]]))  # the left lets go here
    sim.step(30 * sim.steps_per_control)
    with pytest.raises(PlanError, match="no recovery"):
        ScriptedExpert(sim, "pepper_swap")
    assert run_from_here(sim, "pepper_swap") == (False, 0)


def test_detours_parse_draw_per_seed_and_refuse_bad_ranges() -> None:
    """``--place-detours PROB:LO:HI``: offsets drawn per seed (the same seed, the same demo), LO..HI m long,
    for about PROB of the arms; a bad range is an error that says what is expected."""
    from wayvla_sim.scripted import Detours

    d = Detours.parse("0.5:0.02:0.06")
    assert str(d) == "0.5:0.02:0.06"
    draws = [d.draw(s) for s in range(200)]
    assert all(np.array_equal(a, b) for a, b in zip(d.draw(7), draws[7], strict=True) if a is not None)
    offsets = [o for pair in draws for o in pair if o is not None]
    assert 150 < len(offsets) < 250  # of 400 arms
    r = np.linalg.norm(offsets, axis=1)
    assert r.min() >= 0.02 and r.max() <= 0.06
    assert abs(np.mean(offsets, axis=0)).max() < 0.006  # no direction preferred
    for bad in ("0.5:0.06:0.02", "0:0.02:0.06", "1.5:0.02:0.06", "0.5:0.02:0.3"):
        with pytest.raises(ValueError, match="0 < PROB <= 1"):
            Detours.parse(bad)
    with pytest.raises(ValueError, match="expected PROB:LO:HI"):
        Detours.parse("0.5:0.02")


@pytest.mark.parametrize("task", ["pepper_swap", "pepper_banana"])
def test_a_detoured_demo_stops_off_its_place_then_places_there(sim, task) -> None:
    """A perturbed demo's carry stops at its drawn offset over the place (at carry height), then corrects:
    the episode still succeeds, so the correction is what the demo shows."""
    from wayvla_sim.scripted import CARRY_Z, Detours

    seed = TASKS[task]().eval_seeds[0]
    offsets = Detours(1.0, 0.04, 0.05).draw(seed)
    sim.reset(task, seed)
    lay = sim.task.layout
    places = (lay["right_plate"], lay["left_plate"]) if task == "pepper_swap" else (lay["left_box"], lay["right_box"])
    stops = [np.asarray(p)[:2] + o for p, o in zip(places, offsets, strict=True)]
    closest = [np.inf, np.inf]

    def on_step(i, cmd):
        for j, side in enumerate(robot.ARM_SIDES):
            tcp = sim.tcp_pose(side)[0]
            if abs(tcp[2] - CARRY_Z) < 0.02:
                closest[j] = min(closest[j], float(np.linalg.norm(tcp[:2] - stops[j])))

    ok, steps = run_episode(sim, task, seed, on_step=on_step, detours=offsets)
    assert ok, f"{task} seed {seed} with detours {offsets} failed after {steps} steps"
    assert max(closest) < 0.01, closest  # each arm passed over its off-centre stop


@pytest.mark.parametrize("task", ["shelf_placement", "pepper_swap"])
def test_a_grasp_detour_stops_off_the_object_then_grasps_it(sim, task) -> None:
    """``--grasp-detours``: each arm's approach stops at pre-grasp height over its drawn offset from the object,
    open, then corrects to over the object and grasps it: the episode still succeeds. Drawn from a stream of their
    own: the same PROB:LO:HI gives other offsets than for the places."""
    from wayvla_sim.scripted import Detours

    seed = TASKS[task]().eval_seeds[0]
    rule = Detours(1.0, 0.04, 0.05, "grasp")
    offsets = rule.draw(seed)
    assert not np.allclose(offsets[0], Detours(1.0, 0.04, 0.05).draw(seed)[0])
    sim.reset(task, seed)
    if task == "shelf_placement":
        lay = sim.task.layout
        a, b = lay["active"]
        objs = (a, b) if lay["cells"][a][1] > lay["cells"][b][1] else (b, a)
        objs = tuple(f"{c}_block" for c in objs)
    else:
        left = "red_pepper" if sim.task.layout["red_start"] == "left_plate" else "green_pepper"
        objs = (left, "green_pepper" if left == "red_pepper" else "red_pepper")
    stops = [sim.task.body_pos(sim.data, o)[:2] + off for o, off in zip(objs, offsets, strict=True)]
    closest = [np.inf, np.inf]

    def on_step(i, cmd):
        for j, side in enumerate(robot.ARM_SIDES):
            tcp = sim.tcp_pose(side)[0]
            if cmd[14 + j] > robot.GRIPPER_STROKE_M / 2:  # open: on the way to the grasp
                closest[j] = min(closest[j], float(np.linalg.norm(tcp[:2] - stops[j])))

    ok, steps = run_episode(sim, task, seed, on_step=on_step, grasp_detours=offsets)
    assert ok, f"{task} seed {seed} with grasp detours {offsets} failed after {steps} steps"
    assert max(closest) < 0.01, closest  # each arm passed over its off-object stop


def test_one_arm_s_grasp_detour_keeps_both_grippers_closing_together(sim) -> None:
    """Seed 7027 detours the right arm's approach alone: the left rests over its block as long, so both grippers
    close at the same control step as in the plain demo (before, the left closed first and the right's pads,
    closing beside it, knocked the left's block out: the demo failed)."""
    offsets = (None, np.array([0.0418, -0.0374]))
    first_closed = {}

    def on_step(i, cmd):
        for j in range(2):
            if cmd[14 + j] < robot.GRIPPER_STROKE_M / 2:
                first_closed.setdefault(j, i)

    ok, steps = run_episode(sim, "shelf_placement", 7027, on_step=on_step, grasp_detours=offsets)
    assert ok, f"shelf_placement 7027 with grasp detours {offsets} failed after {steps} steps"
    assert first_closed[0] == first_closed[1], first_closed


def test_a_detour_out_of_reach_is_dropped_so_the_demo_still_succeeds(sim) -> None:
    """Seed 7025's drawn right-arm stop lies past the right arm's reach over the left plate (IK error 2.4 mm):
    the recorder plans without detours there rather than write a failed demo; a reachable one is kept."""
    from wayvla_sim.scripted import NO_DETOURS, PlanError, feasible_detours

    far = (None, np.array([0.037, 0.0181]))
    sim.reset("pepper_swap", 7025)
    with pytest.raises(PlanError, match="right arm cannot reach"):
        ScriptedExpert(sim, "pepper_swap", far)
    assert feasible_detours(sim, "pepper_swap", 7025, far) == (NO_DETOURS, NO_DETOURS)
    near = (np.array([0.02, 0.0]), None)
    assert feasible_detours(sim, "pepper_swap", 7025, near)[0] is near
