"""The paper's three bimanual tasks (§5 "Real robot"): scene objects, seeded initial states, success checks.

Every object is a primitive free body (grasped, carried and placed through contacts and friction only);
fixtures (boxes, plates, the shelf) are mocap bodies, so a seed can move them without recompiling. Table top
is z = 0. Layouts keep every object inside both arms' top-down reach (see ``dual_ar5_5.MOUNTS``) and every
grasp width under the 85 mm stroke.

Success (checked automatically): each object's centre lies inside its target region, the object is at rest
(speed < 5 cm/s) and no finger pad touches it (not held).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from wayvla_core.robots import dual_ar5_5 as robot

OBJ = 'contype="1" conaffinity="3"'
VIS = 'contype="0" conaffinity="0"'
REST_SPEED = 0.05  # m/s
COLORS = {"red": "0.85 0.12 0.1 1", "green": "0.15 0.65 0.15 1", "blue": "0.15 0.3 0.85 1",
          "yellow": "0.95 0.82 0.15 1", "orange": "0.95 0.5 0.1 1", "purple": "0.55 0.25 0.7 1"}


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _free_body(name: str, geoms: str, z: float) -> str:
    return f'<body name="{name}" pos="0 0 {z}"><freejoint name="{name}_free"/>{geoms}</body>'


def pepper_xml(name: str, color: str) -> str:
    # [APPROX] a bell pepper as a 56 mm cylinder with a rounded top and a stem (visual)
    return _free_body(name, (
        f'<geom name="{name}_geom" type="cylinder" size="0.028 0.035" mass="0.12" rgba="{COLORS[color]}" {OBJ}/>'
        f'<geom type="ellipsoid" size="0.028 0.028 0.012" pos="0 0 0.035" rgba="{COLORS[color]}" {VIS}/>'
        f'<geom type="cylinder" size="0.005 0.01" pos="0 0 0.052" rgba="0.2 0.45 0.15 1" {VIS}/>'), 0.035)


def banana_xml(name: str) -> str:
    # [APPROX] a banana as a 15 cm x 36 mm x 34 mm bar with rounded ends (visual)
    return _free_body(name, (
        f'<geom name="{name}_geom" type="box" size="0.075 0.018 0.017" mass="0.12" rgba="{COLORS["yellow"]}" {OBJ}/>'
        f'<geom type="capsule" size="0.012" fromto="0.07 0 0.004 0.09 0 0.016" rgba="0.45 0.35 0.1 1" {VIS}/>'),
        0.017)


def block_xml(name: str, color: str, half: float = 0.022) -> str:
    return _free_body(name, f'<geom name="{name}_geom" type="box" size="{half} {half} {half}" mass="0.08" '
                            f'rgba="{COLORS[color]}" {OBJ}/>', half)


def box_fixture_xml(name: str, inner=(0.11, 0.08), wall=0.008, height=0.06, rgba="0.55 0.4 0.25 1") -> str:
    ix, iy = inner
    g = [f'<geom type="box" size="{ix + wall} {iy + wall} 0.004" pos="0 0 0.004" rgba="{rgba}" {OBJ}/>']
    for sx, sy, hx, hy in ((1, 0, wall / 2, iy + wall), (-1, 0, wall / 2, iy + wall),
                           (0, 1, ix + wall, wall / 2), (0, -1, ix + wall, wall / 2)):
        g.append(f'<geom type="box" size="{hx} {hy} {height / 2}" pos="{sx * (ix + wall / 2)} {sy * (iy + wall / 2)} '
                 f'{height / 2}" rgba="{rgba}" {OBJ}/>')
    return f'<body name="{name}" mocap="true" pos="0 0 0">{"".join(g)}</body>'


def plate_fixture_xml(name: str, radius=0.075) -> str:
    return (f'<body name="{name}" mocap="true" pos="0 0 0"><geom type="cylinder" size="{radius} 0.004" '
            f'pos="0 0 0.004" rgba="0.93 0.93 0.9 1" {OBJ}/></body>')


@dataclass
class Task(ABC):
    """Base: subclasses define the scene, the seeded layout and the success check."""

    name: str = ""
    instruction: str = ""
    step_budget: int = 600  # control steps at 30 Hz
    eval_seeds: tuple[int, ...] = ()
    layout: dict = field(default_factory=dict)  # filled by randomize(): what the expert and checks need

    @abstractmethod
    def objects_xml(self) -> str:
        """Implemented by every task."""

    @abstractmethod
    def randomize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Implemented by every task."""

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Implemented by every task."""

    # --- helpers shared by the tasks -------------------------------------------------------------------------
    @staticmethod
    def place_free(model, data, name: str, xy, z: float, yaw: float) -> None:
        adr = model.joint(f"{name}_free").qposadr[0]
        data.qpos[adr:adr + 3] = (xy[0], xy[1], z)
        data.qpos[adr + 3:adr + 7] = yaw_quat(yaw)
        data.qvel[model.joint(f"{name}_free").dofadr[0]:][:6] = 0.0

    @staticmethod
    def place_mocap(model, data, name: str, xy, yaw: float = 0.0) -> None:
        mid = model.body(name).mocapid[0]
        data.mocap_pos[mid] = (xy[0], xy[1], 0.0)
        data.mocap_quat[mid] = yaw_quat(yaw)

    @staticmethod
    def resting(model, data, name: str) -> bool:
        dof = model.joint(f"{name}_free").dofadr[0]
        return float(np.linalg.norm(data.qvel[dof:dof + 3])) < REST_SPEED

    @staticmethod
    def held(model, data, name: str) -> bool:
        """True if any finger pad touches the body ``name``."""
        bid = model.body(name).id
        pads = {model.geom(f"{s}_pad_{k}").id for s in robot.ARM_SIDES for k in "ab"}
        for c in data.contact[:data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 in pads and model.geom_bodyid[g2] == bid) or (g2 in pads and model.geom_bodyid[g1] == bid):
                return True
        return False

    @staticmethod
    def body_pos(data, name: str) -> np.ndarray:
        return data.body(name).xpos.copy()

    @staticmethod
    def body_yaw(data, name: str) -> float:
        R = data.body(name).xmat.reshape(3, 3)
        return float(np.arctan2(R[1, 0], R[0, 0]))

    def placed(self, model, data, name: str) -> bool:
        return self.resting(model, data, name) and not self.held(model, data, name)

    def targets(self) -> dict[str, Callable[[mujoco.MjData], bool]]:
        """The objects this seed asks to move, each with its "centre inside its target region" check."""
        return {}

    def scene_objects(self) -> list[str]:
        """Every movable object a plan must find, in a fixed order per task (the vision read-out's slots; the
        targets change with the instruction where it picks them, e.g. shelf_placement's two of three blocks)."""
        return list(self.targets())

    def goals(self) -> dict[str, np.ndarray]:
        """Where things must go, fixed order per task: name -> xyz (m) of the region's centre."""
        return {}

    def yaw_symmetry(self, name: str) -> int:
        """How many yaws of target ``name`` look alike to a parallel gripper over a full turn (the scripted grasp
        works modulo 2 pi / n): 2 for an elongated object, 4 for a cube, 0 where the yaw does not matter."""
        return 0

    def stages(self, model, data) -> dict[str, bool]:
        """Sub-goals met now, for progress diagnostics of failed episodes: per target object, ``<obj> grasped``
        (held and lifted 3 cm above its resting height), ``<obj> at target`` (inside its target region) and
        ``<obj> released`` (there, at rest and let go: what success asks of every target at once)."""
        out: dict[str, bool] = {}
        for obj, at_target in self.targets().items():
            lifted = data.body(obj).xpos[2] > self.layout.get("rest_z", {}).get(obj, np.inf) + 0.03
            out[f"{obj} grasped"] = bool(lifted and self.held(model, data, obj))
            out[f"{obj} at target"] = there = at_target(data)
            out[f"{obj} released"] = bool(there and self.placed(model, data, obj))
        return out

    def remember_rest_heights(self, model, data) -> None:
        """Called at the end of ``randomize`` once the objects are placed: the heights ``stages`` lifts from."""
        self.layout["rest_z"] = {obj: float(data.qpos[model.joint(f"{obj}_free").qposadr[0] + 2])
                                 for obj in self.targets()}


def _sample_apart(rng, boxes, n_tries: int = 20000, min_dist: float = 0.09, taken=()) -> list[np.ndarray]:
    """One xy per region box (xlo, xhi, ylo, yhi), at least ``min_dist`` from each other and from ``taken``."""
    for _ in range(n_tries):
        pts = [rng.uniform((b[0], b[2]), (b[1], b[3])) for b in boxes]
        allp = pts + [np.asarray(t) for t in taken]
        if all(np.linalg.norm(allp[i] - allp[j]) >= min_dist for i in range(len(allp)) for j in range(i)):
            return pts
    raise RuntimeError("could not sample a collision-free layout")


@dataclass
class PepperBanana(Task):
    """Put the pepper in the left box and the banana in the right box; three distractors on the table."""

    name: str = "pepper_banana"
    instruction: str = "put the pepper in the left box and the banana in the right box"
    step_budget: int = 600
    eval_seeds: tuple[int, ...] = tuple(range(1000, 1050))
    box_inner: tuple[float, float] = (0.11, 0.08)
    distractors: tuple[tuple[str, str], ...] = (("cube", "blue"), ("can", "green"), ("brick", "purple"))

    def objects_xml(self) -> str:
        d = [block_xml("distractor_cube", "blue", 0.022),
             _free_body("distractor_can", f'<geom name="distractor_can_geom" type="cylinder" size="0.03 0.045" '
                                          f'mass="0.15" rgba="{COLORS["green"]}" {OBJ}/>', 0.045),
             _free_body("distractor_brick", f'<geom name="distractor_brick_geom" type="box" size="0.04 0.025 0.02" '
                                            f'mass="0.1" rgba="{COLORS["purple"]}" {OBJ}/>', 0.02)]
        return "\n".join([pepper_xml("pepper", "red"), banana_xml("banana"), *d,
                          box_fixture_xml("left_box", self.box_inner), box_fixture_xml("right_box", self.box_inner)])

    def randomize(self, model, data, rng) -> None:
        lb = np.array([rng.uniform(-0.17, -0.08), rng.uniform(0.31, 0.35)])
        rb = np.array([rng.uniform(-0.17, -0.08), rng.uniform(-0.35, -0.31)])
        self.place_mocap(model, data, "left_box", lb)
        self.place_mocap(model, data, "right_box", rb)
        pepper, banana, d1, d2, d3 = _sample_apart(rng, [
            (-0.20, -0.02, 0.04, 0.16), (-0.18, -0.04, -0.16, -0.05),
            (-0.22, 0.02, -0.17, 0.17), (-0.22, 0.02, -0.17, 0.17), (-0.22, 0.02, -0.17, 0.17)], min_dist=0.1)
        self.place_free(model, data, "pepper", pepper, 0.035, rng.uniform(-np.pi, np.pi))
        self.place_free(model, data, "banana", banana, 0.017, rng.uniform(-np.pi / 2, np.pi / 2))
        for nm, p, z in (("distractor_cube", d1, 0.022), ("distractor_can", d2, 0.045),
                         ("distractor_brick", d3, 0.02)):
            self.place_free(model, data, nm, p, z, rng.uniform(-np.pi, np.pi))
        self.layout = {"left_box": lb, "right_box": rb}
        self.remember_rest_heights(model, data)

    def targets(self) -> dict[str, Callable[[mujoco.MjData], bool]]:
        return {"pepper": lambda d: self.in_box(d, "pepper", "left_box"),
                "banana": lambda d: self.in_box(d, "banana", "right_box")}

    def yaw_symmetry(self, name: str) -> int:
        return 2 if name == "banana" else 0  # the grasp follows the banana's yaw modulo pi

    def goals(self) -> dict[str, np.ndarray]:
        return {b: np.array([*self.layout[b], 0.0]) for b in ("left_box", "right_box")}

    def in_box(self, data, obj: str, box: str) -> bool:
        p = data.body(obj).xpos
        c = self.layout[box]
        ix, iy = self.box_inner
        return bool(abs(p[0] - c[0]) < ix and abs(p[1] - c[1]) < iy and p[2] < 0.06)

    def success(self, model, data) -> bool:
        return (self.in_box(data, "pepper", "left_box") and self.in_box(data, "banana", "right_box")
                and self.placed(model, data, "pepper") and self.placed(model, data, "banana"))


@dataclass
class PepperSwap(Task):
    """Swap the red and the green pepper between their two plates."""

    name: str = "pepper_swap"
    instruction: str = "swap the red pepper and the green pepper between the plates"
    step_budget: int = 900
    eval_seeds: tuple[int, ...] = tuple(range(2000, 2050))
    plate_radius: float = 0.075
    success_radius: float = 0.05  # pepper centre within 5 cm of the plate centre (plate radius 7.5 cm)

    def objects_xml(self) -> str:
        return "\n".join([pepper_xml("red_pepper", "red"), pepper_xml("green_pepper", "green"),
                          plate_fixture_xml("left_plate", self.plate_radius),
                          plate_fixture_xml("right_plate", self.plate_radius)])

    def randomize(self, model, data, rng) -> None:
        lp = np.array([rng.uniform(-0.16, -0.08), rng.uniform(0.11, 0.15)])
        rp = np.array([rng.uniform(-0.16, -0.08), rng.uniform(-0.15, -0.11)])
        self.place_mocap(model, data, "left_plate", lp)
        self.place_mocap(model, data, "right_plate", rp)
        red_left = bool(rng.integers(2))
        red_plate, green_plate = (lp, rp) if red_left else (rp, lp)
        for nm, c in (("red_pepper", red_plate), ("green_pepper", green_plate)):
            off = rng.uniform(-0.02, 0.02, size=2)
            self.place_free(model, data, nm, c + off, 0.008 + 0.035, rng.uniform(-np.pi, np.pi))
        self.layout = {"left_plate": lp, "right_plate": rp,
                       "red_start": "left_plate" if red_left else "right_plate",
                       "green_start": "right_plate" if red_left else "left_plate"}
        self.remember_rest_heights(model, data)

    def targets(self) -> dict[str, Callable[[mujoco.MjData], bool]]:
        L = self.layout
        return {"red_pepper": lambda d: self.on_plate(d, "red_pepper", L["green_start"]),
                "green_pepper": lambda d: self.on_plate(d, "green_pepper", L["red_start"])}

    def on_plate(self, data, obj: str, plate: str) -> bool:
        p = data.body(obj).xpos
        return bool(np.linalg.norm(p[:2] - self.layout[plate]) < self.success_radius and p[2] < 0.07)

    def success(self, model, data) -> bool:
        L = self.layout
        return (self.on_plate(data, "red_pepper", L["green_start"]) and self.on_plate(data, "green_pepper",
                                                                                        L["red_start"])
                and self.placed(model, data, "red_pepper") and self.placed(model, data, "green_pepper"))


@dataclass
class ShelfPlacement(Task):
    """Put each colored block on the shelf compartment of its color (three compartments, two blocks)."""

    name: str = "shelf_placement"
    instruction: str = "put each block on the shelf compartment of the same color"
    step_budget: int = 900
    eval_seeds: tuple[int, ...] = tuple(range(3000, 3050))
    cell_half: tuple[float, float] = (0.05, 0.06)  # compartment half-extents (x, y), m
    cell_pitch: float = 0.13
    shelf_height: float = 0.08  # board top, m
    block_colors: tuple[str, ...] = ("red", "green", "blue")

    def objects_xml(self) -> str:
        cx, cy = self.cell_half
        h = self.shelf_height
        wood = 'rgba="0.7 0.6 0.45 1"'
        total_y = 1.5 * self.cell_pitch + 0.01
        g = [f'<geom type="box" size="{cx + 0.01} {total_y} {h / 2}" pos="0 0 {h / 2}" {wood} {OBJ}/>',
             f'<geom type="box" size="0.008 {total_y} 0.015" pos="{cx + 0.018} 0 {h + 0.015}" {wood} {OBJ}/>']
        for k in (-1.5, -0.5, 0.5, 1.5):  # dividers, low so the block can come in from above
            g.append(f'<geom type="box" size="{cx} 0.004 0.012" pos="0 {k * self.cell_pitch} {h + 0.012}" '
                     f'{wood} {OBJ}/>')
        for i in range(3):  # color patches, assigned per seed through geom rgba
            g.append(f'<geom name="shelf_patch_{i}" type="box" size="{cx - 0.01} {cy - 0.01} 0.001" '
                     f'pos="0 {(1 - i) * self.cell_pitch} {h + 0.001}" rgba="1 1 1 1" {VIS}/>')
        shelf = f'<body name="shelf" mocap="true" pos="0 0 0">{"".join(g)}</body>'
        blocks = [block_xml(f"{c}_block", c) for c in self.block_colors]
        return "\n".join([shelf, *blocks])

    def randomize(self, model, data, rng) -> None:
        shelf = np.array([rng.uniform(-0.01, 0.02), rng.uniform(-0.015, 0.015)])
        self.place_mocap(model, data, "shelf", shelf)
        cell_colors = list(rng.permutation(self.block_colors))  # cell 0 = +y (left) .. cell 2 = -y (right)
        for i, c in enumerate(cell_colors):
            model.geom_rgba[model.geom(f"shelf_patch_{i}").id] = np.array(COLORS[c].split(), float)
        active = list(rng.choice(self.block_colors, size=2, replace=False))  # the third block is a distractor
        pts = _sample_apart(rng, [(-0.23, -0.15, -0.15, 0.15)] * 3, min_dist=0.09)
        cells = {c: shelf + np.array([0.0, (1 - i) * self.cell_pitch]) for i, c in enumerate(cell_colors)}
        for c, p in zip(self.block_colors, pts, strict=True):
            self.place_free(model, data, f"{c}_block", p, 0.022, rng.uniform(-np.pi / 4, np.pi / 4))
        self.layout = {"shelf": shelf, "cells": cells, "active": active, "cell_colors": cell_colors}
        self.instruction = (f"put the {active[0]} block and the {active[1]} block on the shelf compartments "
                            f"of the same color")
        self.remember_rest_heights(model, data)

    def targets(self) -> dict[str, Callable[[mujoco.MjData], bool]]:
        return {f"{c}_block": (lambda d, c=c: self.on_cell(d, f"{c}_block", c)) for c in self.layout["active"]}

    def yaw_symmetry(self, name: str) -> int:
        return 4  # cubes: the grasp follows their yaw modulo pi / 2

    def scene_objects(self) -> list[str]:
        return [f"{c}_block" for c in self.block_colors]

    def goals(self) -> dict[str, np.ndarray]:  # the compartments by colour: the seed shuffles them
        return {f"{c}_cell": np.array([*self.layout["cells"][c], self.shelf_height]) for c in self.block_colors}

    def on_cell(self, data, obj: str, color: str) -> bool:
        p = data.body(obj).xpos
        c = self.layout["cells"][color]
        cx, cy = self.cell_half
        return bool(abs(p[0] - c[0]) < cx and abs(p[1] - c[1]) < cy and self.shelf_height < p[2] < self.shelf_height
                    + 0.06)

    def success(self, model, data) -> bool:
        return all(self.on_cell(data, f"{c}_block", c) and self.placed(model, data, f"{c}_block")
                   for c in self.layout["active"])


TASKS: dict[str, type[Task]] = {"pepper_banana": PepperBanana, "pepper_swap": PepperSwap,
                                "shelf_placement": ShelfPlacement}


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[name]()
