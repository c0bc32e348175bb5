"""MJCF of the dual AR5-5 + simplified 2F-85 robot on a table, generated from ``wayvla_core.robots.dual_ar5_5``.

Everything kinematic or dynamic comes from the description; this file only decides scene layout and simulation
options. Generated as XML text (readable, diffable, loadable by any MuJoCo tool: ``write_scene_xml``).

Simulation choices (why):
- ``timestep = 1/600 s``: 30 Hz control is exactly 20 physics steps. Stability with grasped objects: pads squeeze
  ~0.1 kg objects at up to 80 N through soft contacts, and the servos are stiff (kp up to 3000 N m/rad);
  measured with the scripted experts on 8 seeds per task: 2 ms solved 24/24, 4 ms failed 2 of 24, so
  1/600 s keeps a ~1.2x margin under the 2 ms that works and gives an integer step count per control step.
- ``cone="elliptic"``, ``impratio=10``, ``condim=4`` on pads and objects (torsional friction): objects held
  by friction alone do not slip or spin out of the pads (MuJoCo's recommended settings for grasping).
- Lights ``castshadow="false"`` and ``<quality shadowsize="0" offsamples="0"/>``: shadows and multisampling
  dominate llvmpipe rendering cost (docs/environment.md: 116 ms -> 5 ms per 224x224 frame).
- Collision groups: objects and fixtures collide with everything; arm links and fingers collide with objects,
  fixtures and the table top, never with each other (no self-collision model) nor with their pedestals.
"""

from __future__ import annotations

import numpy as np

from wayvla_core.profiles import get_profile
from wayvla_core.robots import dual_ar5_5 as robot

TIMESTEP = 1.0 / 600.0
CAMERAS = get_profile("dual_arm").camera_names  # the robot profile names the cameras; the MJCF places them
TABLE_HALF = (0.55, 0.65, 0.02)  # table top half-extents, m; the top surface is z = 0
TABLE_CENTER_X = -0.05

# contype/conaffinity bits: 1 = world/objects, 2 = robot
OBJ = 'contype="1" conaffinity="3"'  # objects, fixtures, table top: collide with everything
ROBOT = 'contype="2" conaffinity="0"'  # robot: collides with bit-2-affine geoms (objects/fixtures/table) only
STATIC = 'contype="1" conaffinity="1"'  # pedestals, legs: world only


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def rpy_to_quat(rpy) -> np.ndarray:
    """URDF rpy (fixed-axis X, Y, Z) -> MuJoCo quaternion (w, x, y, z)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r / 2), np.sin(r / 2), np.cos(p / 2), np.sin(p / 2), np.cos(y / 2), np.sin(y / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera ``xyaxes`` so the camera (looking along its -z) at ``pos`` looks at ``target``."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(-f, x)
    return np.concatenate([x, y])


def _arm_xml(mount: robot.ArmMount) -> str:
    s = mount.side
    g = robot.GRIPPER
    out = [f'<body name="{s}_base" pos="{_f(mount.xyz)}" quat="{_f(rpy_to_quat(mount.rpy))}">',
           f'<geom name="{s}_base_geom" type="cylinder" size="0.07 0.04" pos="0 0 0.04" class="arm" {ROBOT}/>']
    for i, (j, link) in enumerate(zip(robot.AR5_5_JOINTS, robot.arm_links(s), strict=True)):
        nxt = robot.AR5_5_JOINTS[i + 1].xyz if i + 1 < robot.ARM_DOF else robot.FLANGE_XYZ
        ixx, iyy, izz, ixy, ixz, iyz = link.inertia
        r = robot.LINK_RADII[i]
        out += [
            f'<body name="{s}_link{i + 1}" pos="{_f(j.xyz)}" quat="{_f(rpy_to_quat(j.rpy))}" gravcomp="1">',
            f'<inertial pos="{_f(link.com)}" mass="{link.mass}" fullinertia="{_f((ixx, iyy, izz, ixy, ixz, iyz))}"/>',
            f'<joint name="{s}_joint_{i + 1}" type="hinge" axis="{_f(j.axis)}" range="{_f((j.lower, j.upper))}" '
            f'armature="{robot.ARMATURE[i]}" damping="{robot.JOINT_DAMPING[i]}" limited="true" '
            f'solreflimit="0.004 1"/>',  # stiff end stops (the default 0.02 s lets a fast joint overshoot ~0.1 rad)
        ]
        if np.linalg.norm(nxt) > 1e-6:  # capsule along the link to the next joint origin [APPROX shape]
            out.append(f'<geom name="{s}_link{i + 1}_geom" type="capsule" fromto="0 0 0 {_f(nxt)}" size="{r}" '
                       f'class="arm" {ROBOT}/>')
        else:
            out.append(f'<geom name="{s}_link{i + 1}_geom" type="sphere" size="{r}" class="arm" {ROBOT}/>')
    # simplified 2F-85 at the flange
    px, py, pz = g.palm_size
    fx, fy, fz = g.finger_half
    fmass = g.finger_mass
    out += [
        f'<body name="{s}_gripper" pos="{_f(robot.FLANGE_XYZ)}" gravcomp="1">',
        f'<inertial pos="0 0 {pz}" mass="{g.mass - 2 * fmass}" diaginertia="0.002 0.002 0.001"/>',
        f'<geom name="{s}_coupling" type="cylinder" size="0.038 0.008" pos="0 0 0.008" class="dark" {ROBOT}/>',
        f'<geom name="{s}_palm" type="box" size="{_f((px, py, (g.palm_length - 0.016) / 2))}" '
        f'pos="0 0 {0.016 + (g.palm_length - 0.016) / 2}" class="dark" {ROBOT}/>',
        f'<site name="{s}_tcp" pos="0 0 {g.tcp_offset}" size="0.006" rgba="1 0 1 0.5" group="3"/>',
        f'<camera name="{s}_wrist" pos="-0.1 0 0" xyaxes="{_f(_wrist_xyaxes(g))}" fovy="75"/>',
    ]
    for k, sign in (("a", 1), ("b", -1)):
        out += [
            f'<body name="{s}_finger_{k}" pos="0 0 {g.palm_length}" gravcomp="1">',
            f'<inertial pos="0 {sign * fy} {fz}" mass="{fmass}" diaginertia="2e-5 2e-5 1e-5"/>',
            f'<joint name="{s}_finger_{k}_joint" type="slide" axis="0 {sign} 0" range="0 {g.stroke / 2}" '
            f'damping="{g.finger_damping}" armature="{g.finger_armature}" limited="true"/>',
            f'<geom name="{s}_pad_{k}" type="box" size="{_f((fx, fy, fz))}" pos="0 {sign * fy} {fz}" '
            f'class="pad" {ROBOT}/>',
            '</body>',
        ]
    out.append('</body>')  # gripper
    out += ['</body>'] * robot.ARM_DOF
    out.append('</body>')  # base
    return "\n".join(out)


def _wrist_xyaxes(g: robot.Gripper) -> np.ndarray:
    # in the gripper frame: camera 10 cm off the tool axis (-x), looking along the fingers (tilted 13 deg towards
    # them, so the fingertips and part of the palm show at the top of the image); image "up" = +x of the gripper
    return look_at_xyaxes((-0.1, 0.0, 0.0), (-0.03, 0.0, 0.3), up=(1.0, 0.0, 0.0))


def _actuators_xml() -> str:
    out = []
    for m in robot.MOUNTS:
        s = m.side
        for i, j in enumerate(robot.AR5_5_JOINTS):
            kp, kv = robot.KP[i], robot.KV[i]
            out.append(f'<general name="{s}_joint_{i + 1}" joint="{s}_joint_{i + 1}" gaintype="fixed" '
                       f'biastype="affine" gainprm="{kp}" biasprm="0 {-kp} {-kv}" ctrlrange="{_f((j.lower, j.upper))}" '
                       f'forcerange="{_f((-j.effort, j.effort))}" ctrllimited="true" forcelimited="true"/>')
    g = robot.GRIPPER
    for m in robot.MOUNTS:
        s = m.side
        out.append(f'<general name="{s}_gripper" tendon="{s}_gripper_width" gaintype="fixed" biastype="affine" '
                   f'gainprm="{g.kp}" biasprm="0 {-g.kp} {-g.kv}" ctrlrange="0 {g.stroke}" '
                   f'forcerange="{-g.force} {g.force}" ctrllimited="true" forcelimited="true"/>')
    return "\n".join(out)


def scene_xml(objects_xml: str = "", image_size: int = 224) -> str:
    """Full MJCF text: table, two arms with grippers, three cameras, plus task ``objects_xml`` (worldbody items)."""
    off = max(640, int(image_size))
    tx, ty, tz = TABLE_HALF
    ext_pos = (0.38, 0.0, 0.72)
    ext_xy = look_at_xyaxes(ext_pos, (-0.2, 0.0, 0.02))
    legs = "\n".join(
        f'<geom type="box" size="0.03 0.03 0.365" pos="{TABLE_CENTER_X + sx * (tx - 0.05)} {sy * (ty - 0.05)} -0.405" '
        f'rgba="0.35 0.25 0.18 1" {STATIC}/>' for sx in (-1, 1) for sy in (-1, 1))
    pedestals = "\n".join(
        f'<geom name="{m.side}_pedestal" type="box" size="0.09 0.09 {robot.PEDESTAL_HEIGHT / 2}" '
        f'pos="{m.xyz[0]} {m.xyz[1]} {robot.PEDESTAL_HEIGHT / 2}" rgba="0.25 0.25 0.28 1" {STATIC}/>'
        for m in robot.MOUNTS)
    equalities = "\n".join(f'<joint joint1="{m.side}_finger_b_joint" joint2="{m.side}_finger_a_joint" '
                           f'polycoef="0 1 0 0 0" solref="0.005 1"/>' for m in robot.MOUNTS)
    tendons = "\n".join(f'<fixed name="{m.side}_gripper_width"><joint joint="{m.side}_finger_a_joint" coef="1"/>'
                        f'<joint joint="{m.side}_finger_b_joint" coef="1"/></fixed>' for m in robot.MOUNTS)
    g = robot.GRIPPER
    return f"""<mujoco model="dual_ar5_5">
<compiler angle="radian" autolimits="true"/>
<option timestep="{TIMESTEP:.12g}" integrator="implicitfast" cone="elliptic" impratio="10"/>
<visual>
  <global offwidth="{off}" offheight="{off}"/>
  <quality shadowsize="0" offsamples="0"/>
  <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
</visual>
<default>
  <geom friction="1.0 0.01 0.001" condim="4" solref="0.01 1" solimp="0.95 0.99 0.001"/>
  <default class="arm"><geom rgba="0.92 0.92 0.92 1" condim="3"/></default>
  <default class="dark"><geom rgba="0.15 0.15 0.17 1" condim="3"/></default>
  <default class="pad"><geom rgba="0.1 0.1 0.1 1" friction="{g.pad_friction} 0.02 0.002" condim="4"
      solref="0.005 1" solimp="0.95 0.99 0.001"/></default>
</default>
<asset>
  <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.3 0.32 0.35" rgb2="0.25 0.27 0.3" width="64"
      height="64"/>
  <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
</asset>
<worldbody>
  <light name="key" directional="true" pos="0.5 0.5 2" dir="-0.3 -0.3 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
  <light name="fill" directional="true" pos="-0.5 -0.5 2" dir="0.3 0.3 -1" castshadow="false"
      diffuse="0.25 0.25 0.25"/>
  <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.77" material="floor_mat" {STATIC}/>
  <geom name="table" type="box" size="{tx} {ty} {tz}" pos="{TABLE_CENTER_X} 0 {-tz}" rgba="0.62 0.5 0.38 1" {OBJ}/>
  {legs}
  {pedestals}
  <camera name="external" pos="{_f(ext_pos)}" xyaxes="{_f(ext_xy)}" fovy="58"/>
  {_arm_xml(robot.MOUNTS[0])}
  {_arm_xml(robot.MOUNTS[1])}
  {objects_xml}
</worldbody>
<tendon>
{tendons}
</tendon>
<equality>
{equalities}
</equality>
<actuator>
{_actuators_xml()}
</actuator>
</mujoco>
"""


def write_scene_xml(path: str, objects_xml: str = "", image_size: int = 224) -> None:
    """Write the MJCF for inspection (``python -m mujoco.viewer --mjcf=PATH`` on a desktop)."""
    with open(path, "w") as f:
        f.write(scene_xml(objects_xml, image_size))


def main(argv: list[str] | None = None) -> int:
    """``python -m wayvla_sim.model TASK OUT.xml``: write a task's full MJCF for a MuJoCo viewer."""
    import argparse

    from wayvla_sim.tasks import TASKS, make_task

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("task", choices=list(TASKS))
    ap.add_argument("out", help="output .xml path")
    a = ap.parse_args(argv)
    write_scene_xml(a.out, make_task(a.task).objects_xml())
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
