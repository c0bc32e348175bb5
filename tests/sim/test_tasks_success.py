"""Each task's automatic success check: true on a hand-built success state, false on the initial state and on
near-misses (object just outside its target region, or in the wrong place)."""

from __future__ import annotations

import numpy as np
import pytest

from wayvla_sim.sim import TASKS, DualArmSim


@pytest.fixture(scope="module")
def sim() -> DualArmSim:
    return DualArmSim(image_size=64, cameras=())


def settle(sim: DualArmSim, seconds: float = 0.6) -> None:
    sim.step(int(seconds / sim.dt))


def put(sim: DualArmSim, name: str, xy, z: float) -> None:
    sim.task.place_free(sim.model, sim.data, name, xy, z, 0.0)


def test_every_task_has_instruction_budget_and_50_fixed_seeds(sim):
    for name in TASKS:
        instr = sim.reset(name, 0)
        t = sim.task
        assert t.name == name and instr == t.instruction and len(instr) > 10
        assert len(t.eval_seeds) == 50 and len(set(t.eval_seeds)) == 50
        assert t.eval_seeds == TASKS[name]().eval_seeds  # fixed, not drawn
        assert 100 < t.step_budget <= 1800


@pytest.mark.parametrize("task", list(TASKS))
def test_initial_states_are_not_successes_and_vary_with_the_seed(sim, task):
    layouts = []
    for seed in TASKS[task]().eval_seeds[:5]:
        sim.reset(task, seed)
        assert not sim.success()
        layouts.append(sim.data.qpos.copy())
    assert not np.allclose(layouts[0], layouts[1])


def test_pepper_banana_success_and_near_misses(sim):
    sim.reset("pepper_banana", 1000)
    lb, rb = sim.task.layout["left_box"], sim.task.layout["right_box"]
    put(sim, "pepper", lb, 0.05)
    put(sim, "banana", rb, 0.03)
    settle(sim)
    assert sim.success()
    # near miss: banana just outside the right box's outer wall (beyond the 8 cm inner half-width)
    put(sim, "banana", rb + np.array([0.0, -0.11]), 0.02)
    settle(sim)
    assert not sim.success()
    # wrong boxes
    put(sim, "pepper", rb + np.array([0.05, 0.0]), 0.05)
    put(sim, "banana", lb, 0.03)
    settle(sim)
    assert not sim.success()


def test_pepper_swap_success_and_near_misses(sim):
    sim.reset("pepper_swap", 2000)
    L = sim.task.layout
    red_target, green_target = L[L["green_start"]], L[L["red_start"]]
    put(sim, "red_pepper", red_target, 0.045)
    put(sim, "green_pepper", green_target, 0.045)
    settle(sim)
    assert sim.success()
    # near miss: green pepper on the table 9 cm beside its target plate's centre (plate radius 7.5 cm)
    put(sim, "green_pepper", green_target + np.array([-0.09, 0.0]), 0.036)
    settle(sim)
    assert not sim.success()
    # not swapped: both peppers back on their start plates
    put(sim, "red_pepper", L[L["red_start"]], 0.045)
    put(sim, "green_pepper", L[L["green_start"]], 0.045)
    settle(sim)
    assert not sim.success()


def test_shelf_placement_success_and_near_misses(sim):
    sim.reset("shelf_placement", 3000)
    t = sim.task
    a, b = t.layout["active"]
    cells = t.layout["cells"]
    for c in (a, b):
        put(sim, f"{c}_block", cells[c], t.shelf_height + 0.03)
    settle(sim)
    assert sim.success()
    # near miss: block left on the table right in front of the shelf (below its compartment)
    put(sim, f"{a}_block", cells[a] + np.array([-0.11, 0.0]), 0.025)
    settle(sim)
    assert not sim.success()
    # wrong compartment: the two blocks swapped
    put(sim, f"{a}_block", cells[b], t.shelf_height + 0.03)
    put(sim, f"{b}_block", cells[a], t.shelf_height + 0.03)
    settle(sim)
    assert not sim.success()


def test_a_falling_object_is_not_a_success(sim):
    """Success needs the objects at rest: just after being dropped into place, the check is still false."""
    sim.reset("shelf_placement", 3001)
    t = sim.task
    for c in t.layout["active"]:
        put(sim, f"{c}_block", t.layout["cells"][c], t.shelf_height + 0.08)
    sim.step(30)  # 50 ms into a 5 cm fall
    assert not sim.success()
    settle(sim)
    assert sim.success()
