"""Scripted experts for the three tasks: pinocchio IK for pre-grasp / grasp / lift / place poses, ruckig
(community, offline ``Ruckig(dofs, dt)`` + per-step ``update``) for jerk-limited 14-joint trajectories at 30 Hz.

An expert reads the object poses from the sim once at the start (privileged state, as a human teleoperator
would see them), plans keyframes for both arms, and yields one 16-vector position command per 30 Hz control
step (14 arm joints, rad; 2 gripper widths, m).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from wayvla_core.robots import dual_ar5_5 as robot
from wayvla_sim.kinematics import DualArmKinematics, top_down_pose

CONTROL_HZ = 30.0
OPEN, CLOSED = robot.GRIPPER_STROKE_M, 0.0
SPEED = 0.5  # fraction of the description's velocity / acceleration / jerk limits used by the expert
PRE_GRASP = 0.12  # pre-grasp height above the grasp, m
MIN_CLEARANCE = 0.04  # lowest pre-grasp height of a pick that starts low (a takeover), m
CARRY_Z = 0.20  # TCP height while carrying, m (clears box walls, the shelf and the other objects)
_KIN: DualArmKinematics | None = None


def kinematics() -> DualArmKinematics:
    global _KIN
    if _KIN is None:
        _KIN = DualArmKinematics()
    return _KIN


def grasped_objects(q: np.ndarray, closed: np.ndarray, objects_xy: dict[str, np.ndarray]) -> dict[str, str | None]:
    """Per arm (``robot.ARM_SIDES``), the object of ``objects_xy`` (name -> xy, m) nearest its TCP where its gripper
    is first commanded closed (None: it never closes). q [T, n_config] commanded joints, closed [T, arms] bool."""
    kin, out = kinematics(), {}
    for i, side in enumerate(robot.ARM_SIDES):
        hit = np.flatnonzero(closed[:, i])
        if not len(hit) or not objects_xy:
            out[side] = None
            continue
        tcp = kin.fk(np.asarray(q[hit[0]], np.float64), side).translation[:2]
        out[side] = min(objects_xy, key=lambda o: float(np.linalg.norm(np.asarray(objects_xy[o])[:2] - tcp)))
    return out


@dataclass
class Key:
    """One keyframe: both arms' joint targets, both gripper widths, control steps to hold after arriving."""

    q: np.ndarray  # (14,)
    grip: np.ndarray  # (2,)
    hold: int = 0


@dataclass
class ArmKey:
    """One arm's keyframe: a TCP target (pos, closing yaw) or None = the arm's home pose."""

    pos: np.ndarray | None
    yaw: float
    grip: float
    hold: int = 0


def _wrap_near(yaw: float, ref: float, period: float) -> float:
    """The angle equivalent to ``yaw`` modulo ``period`` closest to ``ref``."""
    return float(yaw + period * np.round((ref - yaw) / period))


def grasp_period(task, name: str) -> float:
    """The grasp symmetry period about z of target ``name`` (2 pi / ``Task.yaw_symmetry``, the one the object
    read-outs learn); a tiny one where the yaw does not matter, so that the arm's natural yaw is taken."""
    n = task.yaw_symmetry(name)
    return 2 * np.pi / n if n else 1e-3


def natural_yaw(side: str, pos) -> float:
    """Closing direction the arm reaches without twisting its wrist: perpendicular to the base->target ray."""
    base = robot.MOUNTS[robot.ARM_SIDES.index(side)].xyz
    return float(np.arctan2(pos[1] - base[1], pos[0] - base[0]) + np.pi / 2)


def pick_place(side: str, obj_pos, obj_yaw: float, sym: float, grasp_z: float, place_pos, place_yaw: float | None,
               place_sym: float, release_z: float, carry_z: float = CARRY_Z, park=None,
               grasp_ref_yaw: float | None = None, tcp_z: float | None = None,
               detour: np.ndarray | None = None, grasp_detour: np.ndarray | None = None) -> list[ArmKey]:
    """Keyframes of one pick-and-place. ``sym``: the object's grasp symmetry period about z (pi for a bar, pi/2 for
    a cube, small for a cylinder); grasp closes across the object's local x axis rotated by pi/2.
    ``place_yaw`` None = any orientation (use the natural one). ``park``: (pos) to hold at before placing.
    ``grasp_ref_yaw``: preferred closing direction (default: the arm's natural one). ``tcp_z``: the TCP's height
    now; a pick that starts below the pre-grasp height (a takeover mid-descent) corrects its xy at that height, no
    lower than ``MIN_CLEARANCE`` above the grasp, instead of rising back first (what a policy would learn from the
    recovery: to hover). ``detour``: an xy offset from the place; the carry stops over that point first, then
    corrects to the place (a demo of what to do when a carry ends off-centre, which unperturbed demos never show).
    ``grasp_detour``: the same for the approach: an xy offset from the object; the arm stops at pre-grasp height
    over that point first, then corrects to over the object (a demo of an approach that ends off the object)."""
    obj_pos = np.asarray(obj_pos, float)
    ref = natural_yaw(side, obj_pos) if grasp_ref_yaw is None else grasp_ref_yaw
    g_yaw = _wrap_near(obj_yaw + np.pi / 2, ref, sym)
    above_z = grasp_z + PRE_GRASP if tcp_z is None else float(np.clip(tcp_z, grasp_z + MIN_CLEARANCE,
                                                                        grasp_z + PRE_GRASP))
    above = np.array([obj_pos[0], obj_pos[1], above_z])
    grasp = np.array([obj_pos[0], obj_pos[1], grasp_z])
    lift = np.array([obj_pos[0], obj_pos[1], carry_z])
    place_pos = np.asarray(place_pos, float)
    p_nat = natural_yaw(side, place_pos)
    # the object turns with the gripper: object yaw at place = obj_yaw + (p_yaw - g_yaw)
    p_yaw = p_nat if place_yaw is None else _wrap_near(place_yaw + np.pi / 2, p_nat, place_sym)
    keys = [] if grasp_detour is None else [
        ArmKey(np.array([obj_pos[0] + grasp_detour[0], obj_pos[1] + grasp_detour[1], above_z]), g_yaw, OPEN,
               hold=DETOUR_HOLD)]
    keys += [ArmKey(above, g_yaw, OPEN), ArmKey(grasp, g_yaw, OPEN, hold=4), ArmKey(grasp, g_yaw, CLOSED, hold=12),
             ArmKey(lift, g_yaw, CLOSED)]
    if park is not None:
        keys.append(ArmKey(np.asarray(park, float), natural_yaw(side, park), CLOSED))
    if detour is not None:
        off = np.array([place_pos[0] + detour[0], place_pos[1] + detour[1], carry_z])
        keys.append(ArmKey(off, p_yaw, CLOSED, hold=DETOUR_HOLD))
    keys += [ArmKey(np.array([place_pos[0], place_pos[1], carry_z]), p_yaw, CLOSED),
             ArmKey(np.array([place_pos[0], place_pos[1], release_z]), p_yaw, CLOSED, hold=4),
             ArmKey(np.array([place_pos[0], place_pos[1], release_z]), p_yaw, OPEN, hold=10),
             ArmKey(np.array([place_pos[0], place_pos[1], carry_z]), p_yaw, OPEN)]
    return keys


DETOUR_HOLD = 3  # control steps the off-centre stop is held: the arm rests there, as while a plan is decoded
DETOUR_KINDS = {"place": 0xDE70, "grasp": 0x6A5D}  # what a detour perturbs -> its random stream's key


@dataclass(frozen=True)
class Detours:
    """Perturbed demos (DART-style): each arm's carry ends, with probability ``prob``, at an xy offset of
    ``lo``..``hi`` m in a random direction from its place, then corrects to it (``at="place"``); or its approach
    ends so far off its object, then corrects to over it (``at="grasp"``). Drawn per seed, each kind from a
    stream of its own."""

    prob: float
    lo: float
    hi: float
    at: str = "place"

    def __post_init__(self) -> None:
        if not (0.0 < self.prob <= 1.0 and 0.0 < self.lo <= self.hi <= 0.15):
            raise ValueError(f"detours {self}: need 0 < PROB <= 1 and 0 < LO <= HI <= 0.15 m")
        if self.at not in DETOUR_KINDS:
            raise ValueError(f"detours at {self.at!r}: one of {', '.join(DETOUR_KINDS)}")

    @classmethod
    def parse(cls, text: str, at: str = "place") -> Detours:
        """``PROB:LO:HI`` (the --place-detours / --grasp-detours argument), e.g. ``0.5:0.02:0.06``."""
        try:
            prob, lo, hi = (float(x) for x in text.split(":"))
        except ValueError:
            raise ValueError(f"--{at}-detours {text!r}: expected PROB:LO:HI, e.g. 0.5:0.02:0.06") from None
        return cls(prob, lo, hi, at)

    def __str__(self) -> str:
        return f"{self.prob:g}:{self.lo:g}:{self.hi:g}"

    def draw(self, seed: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The (left, right) xy offsets of episode ``seed``; None where that arm carries straight to its place."""
        rng = np.random.default_rng([seed, DETOUR_KINDS[self.at]])
        out = []
        for _ in robot.ARM_SIDES:
            hit, r, a = rng.random() < self.prob, rng.uniform(self.lo, self.hi), rng.uniform(0, 2 * np.pi)
            out.append(np.array([r * np.cos(a), r * np.sin(a)]) if hit else None)
        return out[0], out[1]


NO_DETOURS: tuple[None, None] = (None, None)


def in_step(grasp_detours: tuple) -> tuple:
    """Grasp offsets for two arms that pick side by side: where one arm's approach is detoured, the other rests
    over its own object as long (a zero offset), so that their keyframes stay paired and both grippers close at
    once (one arm's pads closing next to the other's closed ones knocked its block out)."""
    if all(o is None for o in grasp_detours) or all(o is not None for o in grasp_detours):
        return grasp_detours
    return tuple(np.zeros(2) if o is None else o for o in grasp_detours)


def feasible_detours(sim, task: str, seed: int, detours: tuple, grasp_detours: tuple = NO_DETOURS
                     ) -> tuple[tuple, tuple]:
    """(place, grasp) offsets as given if the expert can plan them from (task, seed)'s reset, else none (an
    off-centre stop out of an arm's reach): a perturbed demo is still a demo that succeeds. Leaves the sim reset
    to (task, seed)."""
    sim.reset(task, seed)
    if all(o is None for o in (*detours, *grasp_detours)):
        return NO_DETOURS, NO_DETOURS
    try:
        ScriptedExpert(sim, task, detours, grasp_detours)
    except PlanError:
        return NO_DETOURS, NO_DETOURS
    return detours, grasp_detours


class PlanError(RuntimeError):
    pass


def solve_arm(side: str, keys: list[ArmKey], q_start: np.ndarray) -> list[tuple[np.ndarray, float, int]]:
    """IK each keyframe of one arm, chained (each seeded by the previous solution) -> [(q7, grip, hold)]."""
    kin = kinematics()
    arm = slice(0, 7) if side == "left" else slice(7, 14)
    home = robot.home_configuration()[:14]
    q = np.array(q_start, float)
    out = []
    for k in keys:
        if k.pos is None:
            q[arm] = home[arm]
        else:
            seed = q.copy()
            best = None
            for yaw in (k.yaw, k.yaw + np.pi, k.yaw - np.pi):  # the gripper is symmetric under a half turn
                if best is not None and yaw != k.yaw and best[1] < 1e-3:
                    break
                qs, err = kin.ik(side, top_down_pose(k.pos, yaw), seed, home)
                # prefer small error, then small joint motion
                score = err + 0.002 * np.abs(qs[arm] - seed[arm]).sum()
                if best is None or score < best[2]:
                    best = (qs, err, score)
            if best[1] > 2e-3:
                raise PlanError(f"{side} arm cannot reach {np.round(k.pos, 3)} (IK error {best[1] * 1000:.1f} mm)")
            q = best[0]
        out.append((q[arm].copy(), k.grip, k.hold))
    return out


def merge(q_start: np.ndarray, grip_start: np.ndarray, left: list | None = None,
          right: list | None = None) -> list[Key]:
    """Run two arms' solved keyframes in parallel (the shorter list holds its last keyframe)."""
    left, right = left or [], right or []
    n = max(len(left), len(right))
    q = np.array(q_start, float)
    grip = np.array(grip_start, float)
    keys = []
    for i in range(n):
        hold = 0
        for j, lst in enumerate((left, right)):
            if i < len(lst):
                qa, g, h = lst[i]
                q[7 * j:7 * j + 7] = qa
                grip[j] = g
                hold = max(hold, h)
        keys.append(Key(q.copy(), grip.copy(), hold))
    return keys


def home_keys(side: str) -> list[ArmKey]:
    return [ArmKey(None, 0.0, OPEN)]


class ScriptedExpert:
    """Plans from the sim's current state; ``next_command(t_step)`` / iteration yields 30 Hz (16,) commands."""

    def __init__(self, sim, task_name: str, detours: tuple = NO_DETOURS, grasp_detours: tuple = NO_DETOURS) -> None:
        if task_name not in PLANNERS:
            raise ValueError(f"no scripted expert for task {task_name!r}; known: {', '.join(PLANNERS)}")
        self.sim = sim
        q0 = sim.command()
        self.keys: list[Key] = PLANNERS[task_name](sim, q0[:14], q0[14:], detours, in_step(grasp_detours))
        self._q0 = q0
        self._it = self._commands()
        self._t = 0
        self._last: np.ndarray | None = None

    def _commands(self) -> Iterator[np.ndarray]:
        dt = 1.0 / CONTROL_HZ
        otg = Ruckig(14, dt)
        inp, out = InputParameter(14), OutputParameter(14)
        inp.max_velocity = SPEED * robot.velocity_limits()
        inp.max_acceleration = SPEED * robot.acceleration_limits()
        inp.max_jerk = SPEED * robot.jerk_limits()
        inp.current_position = self._q0[:14]
        inp.current_velocity = np.zeros(14)
        inp.current_acceleration = np.zeros(14)
        pos = np.array(self._q0[:14])
        for k in self.keys:
            inp.target_position = k.q
            inp.target_velocity = np.zeros(14)
            inp.target_acceleration = np.zeros(14)
            while True:
                res = otg.update(inp, out)
                if res not in (Result.Working, Result.Finished):
                    raise PlanError(f"ruckig failed: {res}")
                pos = np.array(out.new_position)
                out.pass_to_input(inp)
                yield np.concatenate([pos, k.grip])
                if res == Result.Finished:
                    break
            for _ in range(k.hold):
                yield np.concatenate([pos, k.grip])

    def __iter__(self) -> Iterator[np.ndarray]:
        return self._it

    def next_command(self, t_step: int) -> np.ndarray | None:
        """The command for control step ``t_step`` (0, 1, 2, ... in order); None once the script is done."""
        if t_step != self._t:
            raise ValueError(f"next_command expects consecutive steps; expected {self._t}, got {t_step}")
        self._t += 1
        self._last = next(self._it, None)
        return self._last


# --- per-task planners ------------------------------------------------------------------------------------------

def tcp_height(sim, side: str) -> float:
    """The arm's TCP height now, m (at the reset pose far above every pre-grasp height)."""
    return float(sim.tcp_pose(side)[0][2])


def _plan_pepper_banana(sim, q0, g0, detours=NO_DETOURS, grasp_detours=NO_DETOURS) -> list[Key]:
    t, d = sim.task, sim.data
    pep, ban = t.body_pos(d, "pepper"), t.body_pos(d, "banana")
    lb, rb = t.layout["left_box"], t.layout["right_box"]
    left = pick_place("left", pep, 0.0, grasp_period(t, "pepper"), 0.038, lb, None, np.pi,
                      release_z=0.008 + 0.035 + 0.03, tcp_z=tcp_height(sim, "left"), detour=detours[0],
                      grasp_detour=grasp_detours[0])
    right = pick_place("right", ban, t.body_yaw(d, "banana"), grasp_period(t, "banana"), 0.035, rb, 0.0, np.pi,
                       release_z=0.008 + 0.017 + 0.03, tcp_z=tcp_height(sim, "right"), detour=detours[1],
                       grasp_detour=grasp_detours[1])
    L = solve_arm("left", left + home_keys("left"), q0)
    R = solve_arm("right", right + home_keys("right"), q0)
    return merge(q0, g0, L, R) + [Key(np.concatenate([L[-1][0], R[-1][0]]), np.full(2, OPEN), hold=10)]


RESUMES_HELD = frozenset({"pepper_swap"})  # tasks whose expert also plans from a grasp made (a takeover mid-carry)
HOLD_RADIUS = 0.05  # an object this close to a closed gripper's TCP is held, m
NEAR_TARGET = 0.12  # a holding arm this close (xy) to its target plate places from where it is, m


def holding(sim, side: str, obj: str, g0: np.ndarray) -> bool:
    """Whether ``side``'s gripper is commanded closed with ``obj`` in it (a takeover mid-carry)."""
    closed = g0[robot.ARM_SIDES.index(side)] < OPEN / 2
    return bool(closed and np.linalg.norm(sim.task.body_pos(sim.data, obj) - sim.tcp_pose(side)[0]) < HOLD_RADIUS)


def _plan_pepper_swap(sim, q0, g0, detours=NO_DETOURS, grasp_detours=NO_DETOURS) -> list[Key]:
    t, d = sim.task, sim.data
    lay = t.layout
    left_obj = "red_pepper" if lay["red_start"] == "left_plate" else "green_pepper"
    right_obj = "green_pepper" if left_obj == "red_pepper" else "red_pepper"
    pl, pr = t.body_pos(d, left_obj), t.body_pos(d, right_obj)
    lp, rp = lay["left_plate"], lay["right_plate"]
    rz = 0.008 + 0.035 + 0.025
    held = bool(np.any(g0 < OPEN / 2))  # a takeover after a grasp: no approach to perturb
    gd = NO_DETOURS if held else grasp_detours
    lk = pick_place("left", pl, 0.0, grasp_period(t, left_obj), 0.046, rp, None, np.pi, rz,
                    tcp_z=tcp_height(sim, "left"), detour=detours[0], grasp_detour=gd[0])
    rk = pick_place("right", pr, 0.0, grasp_period(t, right_obj), 0.046, lp, None, np.pi, rz,
                    tcp_z=tcp_height(sim, "right"), detour=detours[1], grasp_detour=gd[1])
    n_pick = 4 + (gd[0] is not None)  # each pick's keys up to its lift (in_step: both arms detoured or neither)
    park_l, park_r = np.array([-0.17, 0.36, CARRY_Z]), np.array([-0.17, -0.36, CARRY_Z])
    if held:  # carry on from what each arm holds
        return _swap_from_held(sim, q0, g0, (left_obj, right_obj), (rp, lp), (lk[4:], rk[4:]), (park_l, park_r))
    # phase 1 (parallel): both arms pick and carry to their parking spots
    ln = [k for k in lk[:n_pick]] + [ArmKey(park_l, natural_yaw("left", park_l), CLOSED)]
    rn = [k for k in rk[:n_pick]] + [ArmKey(park_r, natural_yaw("right", park_r), CLOSED)]
    L1, R1 = solve_arm("left", ln, q0), solve_arm("right", rn, q0)
    keys = merge(q0, g0, L1, R1)
    q, g = keys[-1].q, keys[-1].grip
    # phase 2: left places onto the right plate and goes home; phase 3: right places onto the left plate
    L2 = solve_arm("left", lk[n_pick:] + home_keys("left"), q)
    keys += merge(q, g, L2, None)
    q, g = keys[-1].q, keys[-1].grip
    R2 = solve_arm("right", rk[n_pick:] + home_keys("right"), q)
    keys += merge(q, g, None, R2)
    return keys + [Key(keys[-1].q, np.full(2, OPEN), hold=10)]


def _swap_from_held(sim, q0, g0, objs, targets, place_keys, parks) -> list[Key]:
    """pepper_swap's expert from a state after a grasp, in the demos' order: an arm holding its pepper parks
    (unless it is already over its target plate), the left places, then the right; an arm that let go goes home,
    if its pepper lies on its target plate. Anything else (a pepper dropped elsewhere) is a PlanError."""
    t, d = sim.task, sim.data
    held = [holding(sim, s, o, g0) for s, o in zip(robot.ARM_SIDES, objs, strict=True)]
    done = [not h and t.on_plate(d, o, p) for h, o, p in zip(held, objs, ("right_plate", "left_plate"), strict=True)]
    if not all(h or k for h, k in zip(held, done, strict=True)) or (done[1] and held[0]):
        raise PlanError(f"pepper_swap from here: held {held}, placed {done}: no recovery the demos show")
    pre, place = [], []
    for i, side in enumerate(robot.ARM_SIDES):
        tcp = sim.tcp_pose(side)[0]
        if done[i]:
            pre.append(home_keys(side))
            place.append([])
            continue
        rise = ArmKey(np.array([tcp[0], tcp[1], max(tcp[2], CARRY_Z)]), natural_yaw(side, tcp), CLOSED)
        near = np.linalg.norm(tcp[:2] - np.asarray(targets[i])[:2]) < NEAR_TARGET and (i == 0 or not held[0])
        pre.append([] if near else [rise, ArmKey(parks[i], natural_yaw(side, parks[i]), CLOSED)])
        place.append(place_keys[i] + home_keys(side))
    L1 = solve_arm("left", pre[0], q0) if pre[0] else None
    R1 = solve_arm("right", pre[1], q0) if pre[1] else None
    keys = merge(q0, g0, L1, R1) or [Key(np.array(q0, float), np.array(g0, float))]
    for i, side in enumerate(robot.ARM_SIDES):  # the left places first, then the right
        if place[i]:
            q, g = keys[-1].q, keys[-1].grip
            arm = solve_arm(side, place[i], q)
            keys += merge(q, g, arm if i == 0 else None, arm if i == 1 else None)
    return keys + [Key(keys[-1].q, np.full(2, OPEN), hold=10)]


def _plan_shelf(sim, q0, g0, detours=NO_DETOURS, grasp_detours=NO_DETOURS) -> list[Key]:
    t, d = sim.task, sim.data
    lay = t.layout
    a, b = lay["active"]
    # the block whose compartment is further left (+y) goes to the left arm
    lc, rc = (a, b) if lay["cells"][a][1] > lay["cells"][b][1] else (b, a)
    plans = {}
    release = t.shelf_height + 0.022 + 0.032 + 0.013  # block bottom ~3 cm above the board
    carry = 0.21
    for i, (side, c) in enumerate((("left", lc), ("right", rc))):
        p = t.body_pos(d, f"{c}_block")
        # close along y (sideways) so the open pads do not reach towards the shelf in front of the blocks
        plans[side] = pick_place(side, p, t.body_yaw(d, f"{c}_block"), grasp_period(t, f"{c}_block"), 0.035,
                                 lay["cells"][c], None, np.pi / 2, release, carry_z=carry, grasp_ref_yaw=np.pi / 2,
                                 detour=detours[i], grasp_detour=grasp_detours[i])
    pl, pr = t.body_pos(d, f"{lc}_block"), t.body_pos(d, f"{rc}_block")
    if pl[1] > pr[1] - 0.02:  # no crossing: both arms work at once
        L = solve_arm("left", plans["left"] + home_keys("left"), q0)
        R = solve_arm("right", plans["right"] + home_keys("right"), q0)
        keys = merge(q0, g0, L, R)
    else:  # the arms' paths would cross: one after the other
        L = solve_arm("left", plans["left"] + home_keys("left"), q0)
        keys = merge(q0, g0, L, None)
        R = solve_arm("right", plans["right"] + home_keys("right"), keys[-1].q)
        keys += merge(keys[-1].q, keys[-1].grip, None, R)
    return keys + [Key(keys[-1].q, np.full(2, OPEN), hold=10)]


PLANNERS: dict[str, Callable] = {"pepper_banana": _plan_pepper_banana, "pepper_swap": _plan_pepper_swap,
                                 "shelf_placement": _plan_shelf}


def run_episode(sim, task: str, seed: int, on_step: Callable[[int, np.ndarray], None] | None = None,
                detours: tuple = NO_DETOURS, grasp_detours: tuple = NO_DETOURS) -> tuple[bool, int]:
    """Reset ``sim`` to (task, seed), run the scripted expert at 30 Hz until it is done or the task's step budget
    is spent. ``on_step(step_index, command)`` is called each control step before the command is applied
    (so a recorder sees the state the command was computed from). ``detours`` / ``grasp_detours``: per-arm
    place / approach offsets
    (``Detours.draw``). Returns (success, control steps)."""
    sim.reset(task, seed)
    return run_from_here(sim, task, on_step, detours=detours, grasp_detours=grasp_detours)


def run_from_here(sim, task: str, on_step: Callable[[int, np.ndarray], None] | None = None,
                  budget: int | None = None, detours: tuple = NO_DETOURS, grasp_detours: tuple = NO_DETOURS
                  ) -> tuple[bool, int]:
    """The scripted expert from the sim's current state (objects where they are now, arms at their last command),
    for at most ``budget`` control steps (default: the task's step budget); as ``run_episode`` otherwise. A plan
    that cannot be made from here (an unreachable pose) is a failed episode of 0 steps."""
    try:
        expert = ScriptedExpert(sim, task, detours, grasp_detours)
    except PlanError:
        return False, 0
    budget = sim.task.step_budget if budget is None else budget
    n = sim.steps_per_control
    steps = 0
    for cmd in expert:
        if steps >= budget:
            break
        if on_step is not None:
            on_step(steps, cmd)
        sim.set_command(cmd)
        sim.step(n)
        steps += 1
    return sim.success(), steps
