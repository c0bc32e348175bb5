"""Dual Rokae AR5-5 (7-DoF) + Robotiq 2F-85 robot: the single source of truth for every kinematic and
dynamic number the stack uses (sim MJCF, pinocchio model, executor limits). A real-robot user edits only this.

Sources
-------
[URDF] RokaeRobot/rokae_ros2, ``rokae_description/urdf/AR5-5_07L-W4C4A2.urdf.xacro`` (commit 9eb10d6):
       joint origins (xyz, rpy), axes, position ranges, velocity and effort limits, link masses, inertias,
       centres of mass, and the flange ("tcp") offset of 0.097 m. The right arm's link inertials come from
       ``AR5-5_07R-W4C4A2.urdf.xacro`` (same commit): its joint table is identical to 07L's, its inertials are
       07L's mirrored in y (and slightly different on links 3-7).
[2F85] Robotiq 2F-85 public spec sheet figures: stroke 85 mm, grip force 20-235 N, mass ~0.9 kg,
       ~0.16 m flange-to-fingertip. The linkage is NOT modelled: see ``Gripper``.
[APPROX] Our own choice, stated where used. Swap in the vendor's numbers where you have them.

This module must stay free of mujoco / pinocchio / ROS imports (wayvla_core is ROS- and sim-free).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ARM_SIDES = ("left", "right")
ARM_DOF = 7
JOINT_NAMES: tuple[str, ...] = tuple(f"{s}_joint_{i}" for s in ARM_SIDES for i in range(1, ARM_DOF + 1))  # 14
GRIPPER_NAMES: tuple[str, ...] = ("left_gripper", "right_gripper")
ALL_JOINT_NAMES: tuple[str, ...] = JOINT_NAMES + GRIPPER_NAMES  # 16, CONVENTIONS.md order
GRIPPER_STROKE_M = 0.085  # [2F85] opening width, m: gripper joint value 0 = closed .. 0.085 = open
GRIPPER_CLOSED_BELOW_M = GRIPPER_STROKE_M / 2  # CONVENTIONS.md: closed iff commanded width < 0.0425 m


@dataclass(frozen=True)
class JointSpec:
    """One revolute joint: its origin in the parent link frame and its limits."""

    xyz: tuple[float, float, float]  # [URDF] joint origin in parent link, m
    rpy: tuple[float, float, float]  # [URDF] joint origin rotation, rad (all zero for the AR5-5)
    axis: tuple[float, float, float]  # [URDF] rotation axis in the joint frame
    lower: float  # [URDF] rad
    upper: float  # [URDF] rad
    velocity: float  # [URDF] rad/s
    effort: float  # [URDF] N m
    acceleration: float  # [APPROX] rad/s^2: not in the URDF; ~2-2.5x velocity, conservative for a 5 kg cobot
    jerk: float  # [APPROX] rad/s^3: not in the URDF; 10x acceleration (smooth but not sluggish profiles)


@dataclass(frozen=True)
class LinkSpec:
    """Inertial data of the child link of the joint with the same index [URDF]."""

    mass: float  # kg
    com: tuple[float, float, float]  # m, in the link frame
    inertia: tuple[float, float, float, float, float, float]  # ixx iyy izz ixy ixz iyz, kg m^2, about the COM


# --- AR5-5 07L arm, joint i connects link(i-1) -> link(i) -----------------------------------------------------
AR5_5_JOINTS: tuple[JointSpec, ...] = (
    JointSpec((0.0, 0.0, 0.0), (0, 0, 0), (0, 0, 1), -3.1067, 3.1067, 3.0543261909900763, 108.0, 7.0, 70.0),
    JointSpec((0.0, 0.0, 0.1745), (0, 0, 0), (0, 1, 0), -2.0944, 2.0944, 3.0543261909900763, 108.0, 7.0, 70.0),
    JointSpec((0.0, 0.0, 0.314), (0, 0, 0), (0, 0, 1), -3.1067, 3.1067, 4.71238898038469, 66.0, 10.0, 100.0),
    JointSpec((0.01, 0.0, 0.0), (0, 0, 0), (0, 1, 0), -1.0472, 2.5307, 5.235987755982989, 66.0, 10.0, 100.0),
    JointSpec((-0.01, 0.0, 0.272), (0, 0, 0), (0, 0, 1), -3.1067, 3.1067, 4.1887902047863905, 19.0, 10.0, 100.0),
    JointSpec((0.0, 0.0, 0.0), (0, 0, 0), (0, 1, 0), -1.0472, 1.0472, 4.1887902047863905, 19.0, 10.0, 100.0),
    JointSpec((0.0, 0.0, 0.0), (0, 0, 0), (1, 0, 0), -1.0472, 1.0472, 4.1887902047863905, 19.0, 10.0, 100.0),
)
AR5_5_LINKS: tuple[LinkSpec, ...] = (  # [URDF] 07L link1..link7 (the base link has no inertial: it is fixed)
    LinkSpec(2.683, (1e-06, -0.000621, 0.167909), (0.00493673, 0.00452344, 0.00432910, 0.0000016, 0.00000198, -2e-7)),
    LinkSpec(2.3, (-2e-05, -0.003081, 0.102986), (0.01151906, 0.00993335, 0.00435237, 0.00000246, -5.5e-7, 0.00082477)),
    LinkSpec(1.862, (0.007097, -0.000659, -0.016531), (0.00519681, 0.00470446, 0.00266752, 0.00001208, 0.00035761,
                                                       0.0000343)),
    LinkSpec(1.234, (-0.007826, -0.004207, 0.073404), (0.0038959, 0.00308657, 0.00188364, -0.00004577, -0.0001728,
                                                       0.00046679)),
    LinkSpec(1.329, (0.000284, 0.001651, -0.084133), (0.00281562, 0.00221084, 0.00182169, 0.00001782, 0.0000165,
                                                      0.000021)),
    LinkSpec(0.93, (0.005406, 0.000612, -3.9e-05), (0.00072078, 0.00085153, 0.00090205, -0.00000217, 0.00000108,
                                                    4.8e-7)),
    LinkSpec(0.33, (-0.00277, 0.000316, 0.054881), (0.00051942, 0.00079132, 0.00045886, -5.2e-7, 0.00003721,
                                                    0.00000265)),
)
AR5_5_07R_LINKS: tuple[LinkSpec, ...] = (  # [URDF] 07R link1..link7 (right-hand variant, used for the right arm)
    LinkSpec(2.683, (-1e-06, 0.000621, 0.167909), (0.00493673, 0.00452344, 0.0043291, 0.0000016, -0.00000198, 2e-7)),
    LinkSpec(2.3, (2e-05, 0.003081, 0.102986), (0.01151906, 0.00993335, 0.00435237, 0.00000246, 5.5e-7, -0.00082477)),
    LinkSpec(1.862, (0.007089, 0.000655, -0.016514), (0.00519617, 0.00470378, 0.00266768, -0.0000127, 0.00035675,
                                                      -0.00003329)),
    LinkSpec(1.234, (-0.007832, 0.004209, 0.073402), (0.00389593, 0.00308688, 0.00188378, 0.00004675, -0.00016955,
                                                      -0.00046659)),
    LinkSpec(1.328, (0.000268, -0.001475, -0.084143), (0.00284294, 0.00221035, 0.0018512, -0.00001276, 0.00001949,
                                                       -0.00002134)),
    LinkSpec(0.93, (0.005172, -0.000614, 5.5e-05), (0.00072274, 0.00087867, 0.00092938, 0.00000186, -0.00000123,
                                                    5.7e-7)),
    LinkSpec(0.332, (-0.002716, 3.1e-05, 0.054983), (0.00052121, 0.00079394, 0.0004599, 2e-7, 0.00003808, 9.8e-7)),
)


def arm_links(side: str) -> tuple[LinkSpec, ...]:
    """Link inertials of the ``side`` arm: 07L for the left, 07R for the right [URDF]."""
    if side not in ARM_SIDES:
        raise ValueError(f"side must be one of {ARM_SIDES}, got {side!r}")
    return AR5_5_LINKS if side == "left" else AR5_5_07R_LINKS


FLANGE_XYZ = (0.0, 0.0, 0.097)  # [URDF] "AR5-5_07L-W4C4A2_tcp" frame in link7: the tool flange

# [APPROX] Collision/visual shapes: the URDF uses meshes we do not ship, so each link is a capsule along the
# segment to the next joint origin (radius below) plus a sphere-ish housing at the joint. Radii fit the
# AR5-5's ~0.12 m shoulder / ~0.09 m wrist housings roughly.
LINK_RADII = (0.060, 0.055, 0.050, 0.045, 0.042, 0.040, 0.038)

# [APPROX] Position-servo gains per joint (the real robot's joint controller is a black box). Torque saturates
# at the URDF effort; kp chosen so a 1 deg error gives 40-50% of that effort on every joint; kv for roughly
# critical damping with the armature below; gravity is compensated (as the robot's controller does).
KP = (3000.0, 3000.0, 1500.0, 1500.0, 400.0, 400.0, 400.0)  # N m / rad
KV = (120.0, 120.0, 60.0, 60.0, 12.0, 12.0, 12.0)  # N m s / rad
ARMATURE = (0.4, 0.4, 0.2, 0.2, 0.05, 0.05, 0.05)  # [APPROX] reflected rotor inertia, kg m^2 (harmonic drives)
JOINT_DAMPING = (1.0, 1.0, 0.5, 0.5, 0.2, 0.2, 0.2)  # [APPROX] viscous friction, N m s / rad


@dataclass(frozen=True)
class Gripper:
    """Simplified Robotiq 2F-85 [APPROX]: the four-bar linkage is replaced by two prismatic fingers that slide
    symmetrically along the palm's y axis (each moves width/2), coupled by an equality constraint and driven by
    one position actuator on their summed travel (= the opening width) with a force limit. Pads stay parallel
    (as the real 2F-85's do in its parallel-grip range); the curved fingertip path is not modelled."""

    stroke: float = GRIPPER_STROKE_M  # [2F85] m
    mass: float = 0.9  # [2F85] kg, palm + fingers
    finger_mass: float = 0.05  # [APPROX] kg each (carved out of the total)
    palm_size: tuple[float, float, float] = (0.045, 0.065, 0.035)  # [APPROX] half-extents of the palm box, m
    palm_length: float = 0.07  # [APPROX] flange -> finger base, m (2F-85 body ~0.07 m + coupling)
    finger_half: tuple[float, float, float] = (0.012, 0.006, 0.030)  # [APPROX] pad half-extents (x, y, z), m
    tcp_offset: float = 0.10  # [APPROX] flange -> TCP (point between the pad centres), m
    force: float = 80.0  # [APPROX] N on the width actuator; 2F-85 spans 20-235 N, 80 N holds our ~0.1 kg objects
    kp: float = 2000.0  # [APPROX] N/m on the width
    # [APPROX] N s/m on the width actuator: damping sits in the finger joints instead, where the implicit
    # integrator handles it (a stiff actuator kv on ~0.1 kg fingers chatters at the force limit)
    kv: float = 0.0
    finger_damping: float = 150.0  # [APPROX] N s/m per finger: free closing speed ~ force/damping, near the 2F-85's
    finger_armature: float = 0.05  # [APPROX] kg, reflected inertia of the finger drive
    speed: float = 0.15  # [2F85] max closing speed 150 mm/s (used for command velocity limits)
    pad_friction: float = 1.5  # [APPROX] rubber-like pads


GRIPPER = Gripper()


@dataclass(frozen=True)
class ArmMount:
    """Base pose of one arm in the world (table-top centre, z up, x away from the robot) [APPROX].
    The arms stand on 0.25 m pedestals at the back edge of the table, 0.50 m apart, facing +x: the AR5-5's
    wrist (j6/j7 each only +-60 deg) needs the shoulder above the work surface to reach a top-down grasp."""

    side: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    home: tuple[float, ...] = field(default_factory=tuple)  # [APPROX] ready pose above the table, rad


PEDESTAL_HEIGHT = 0.25  # [APPROX] m
_HOME = (0.0, 0.35, 0.0, 1.75, 0.0, 1.0, 0.0)  # [APPROX] elbow up, tool pointing down in front of the arm
MOUNTS: tuple[ArmMount, ...] = (
    ArmMount("left", (-0.40, 0.25, PEDESTAL_HEIGHT), home=_HOME),
    ArmMount("right", (-0.40, -0.25, PEDESTAL_HEIGHT), home=_HOME),
)


def _per_joint(attr: str) -> np.ndarray:
    return np.array([getattr(j, attr) for _ in ARM_SIDES for j in AR5_5_JOINTS], dtype=float)


def position_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (14,), rad [URDF]."""
    return _per_joint("lower"), _per_joint("upper")


def velocity_limits() -> np.ndarray:
    """(14,) rad/s [URDF]."""
    return _per_joint("velocity")


def acceleration_limits() -> np.ndarray:
    """(14,) rad/s^2 [APPROX]."""
    return _per_joint("acceleration")


def jerk_limits() -> np.ndarray:
    """(14,) rad/s^3 [APPROX]."""
    return _per_joint("jerk")


def effort_limits() -> np.ndarray:
    """(14,) N m [URDF]."""
    return _per_joint("effort")


def gripper_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (2,), opening width in m."""
    return np.zeros(2), np.full(2, GRIPPER_STROKE_M)


def all_position_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (16,): 14 arm joints (rad) then 2 gripper widths (m)."""
    lo, hi = position_limits()
    glo, ghi = gripper_limits()
    return np.concatenate([lo, glo]), np.concatenate([hi, ghi])


def home_configuration() -> np.ndarray:
    """(16,) ready pose: both arms at their mount's home, grippers open."""
    return np.concatenate([np.array(m.home, dtype=float) for m in MOUNTS] + [np.full(2, GRIPPER_STROKE_M)])
