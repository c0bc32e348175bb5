"""Pinocchio model of the dual AR5-5 (same numbers as the MJCF: both come from ``dual_ar5_5.py``): FK of the two
tool-centre points and damped-least-squares IK with joint limits.

The model is built from a URDF string generated here from the description (so a user who edits the
description changes the sim and the IK together). Configuration vectors are the 14 arm joints in
CONVENTIONS.md order (left_joint_1..7, right_joint_1..7); grippers do not move the TCP.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from wayvla_core.robots import dual_ar5_5 as robot


def _v(x) -> str:
    return " ".join(f"{float(a):.12g}" for a in x)


def urdf_string() -> str:
    """URDF of both arms (world root, fixed mounts, 7 revolute joints each, ``<side>_tcp`` fixed frames)."""
    parts = ['<?xml version="1.0"?>', '<robot name="dual_ar5_5">', '<link name="world"/>']
    for m in robot.MOUNTS:
        s = m.side
        parts += [f'<link name="{s}_base"/>',
                  f'<joint name="{s}_mount" type="fixed"><parent link="world"/><child link="{s}_base"/>'
                  f'<origin xyz="{_v(m.xyz)}" rpy="{_v(m.rpy)}"/></joint>']
        parent = f"{s}_base"
        for i, (j, link) in enumerate(zip(robot.AR5_5_JOINTS, robot.arm_links(s), strict=True)):
            child = f"{s}_link{i + 1}"
            ixx, iyy, izz, ixy, ixz, iyz = link.inertia
            parts += [
                f'<link name="{child}"><inertial><origin xyz="{_v(link.com)}" rpy="0 0 0"/>'
                f'<mass value="{link.mass}"/><inertia ixx="{ixx}" ixy="{ixy}" ixz="{ixz}" iyy="{iyy}" iyz="{iyz}" '
                f'izz="{izz}"/></inertial></link>',
                f'<joint name="{s}_joint_{i + 1}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="{_v(j.xyz)}" rpy="{_v(j.rpy)}"/><axis xyz="{_v(j.axis)}"/>'
                f'<limit lower="{j.lower}" upper="{j.upper}" velocity="{j.velocity}" effort="{j.effort}"/></joint>',
            ]
            parent = child
        tcp = np.asarray(robot.FLANGE_XYZ) + np.array([0.0, 0.0, robot.GRIPPER.tcp_offset])
        parts += [f'<link name="{s}_tcp"/>',
                  f'<joint name="{s}_tcp_joint" type="fixed"><parent link="{parent}"/><child link="{s}_tcp"/>'
                  f'<origin xyz="{_v(tcp)}" rpy="0 0 0"/></joint>']
    parts.append("</robot>")
    return "\n".join(parts)


class DualArmKinematics:
    """FK/IK of both TCPs. ``q`` everywhere is the (14,) arm configuration in CONVENTIONS.md order."""

    def __init__(self) -> None:
        self.model = pin.buildModelFromXML(urdf_string())
        self.data = self.model.createData()
        # our 14-vector index -> pinocchio q index
        self._idx = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in robot.JOINT_NAMES])
        self.frame_ids = {s: self.model.getFrameId(f"{s}_tcp") for s in robot.ARM_SIDES}
        self.lo, self.hi = robot.position_limits()

    def _pin_q(self, q: np.ndarray) -> np.ndarray:
        qp = np.zeros(self.model.nq)
        qp[self._idx] = q
        return qp

    def fk(self, q: np.ndarray, side: str) -> pin.SE3:
        """World pose of ``side``'s TCP for the (14,) configuration ``q``."""
        pin.framesForwardKinematics(self.model, self.data, self._pin_q(np.asarray(q, float)))
        return self.data.oMf[self.frame_ids[side]].copy()

    def ik(self, side: str, target: pin.SE3, q_init: np.ndarray, q_rest: np.ndarray | None = None,
           iters: int = 200, tol: float = 1e-4, damping: float = 1e-3, rot_weight: float = 0.5,
           null_gain: float = 0.05) -> tuple[np.ndarray, float]:
        """Damped-least-squares IK of one arm's TCP to ``target``; the other arm's joints are left as in ``q_init``.

        Joint limits are enforced by clamping each step (with a small margin); redundancy is resolved by a
        null-space pull towards ``q_rest``. Returns (q (14,), final position error m)."""
        arm = slice(0, 7) if side == "left" else slice(7, 14)
        q = np.array(q_init, float)
        rest = np.asarray(q_rest if q_rest is not None else q_init, float)[arm]
        lo, hi = self.lo[arm] + 1e-3, self.hi[arm] - 1e-3
        fid = self.frame_ids[side]
        W = np.diag([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
        pos_err = np.inf
        for _ in range(iters):
            qp = self._pin_q(q)
            pin.framesForwardKinematics(self.model, self.data, qp)
            cur = self.data.oMf[fid]
            # error in the world-aligned frame at the TCP
            dp = target.translation - cur.translation
            dr = pin.log3(target.rotation @ cur.rotation.T)
            err = W @ np.concatenate([dp, dr])
            pos_err = float(np.linalg.norm(dp))
            if pos_err < tol and np.linalg.norm(dr) < 10 * tol:
                break
            J = pin.computeFrameJacobian(self.model, self.data, qp, fid, pin.LOCAL_WORLD_ALIGNED)
            J = W @ J[:, self._idx[arm]]  # (6, 7)
            JJt = J @ J.T + damping * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, err)
            N = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
            dq += N @ (null_gain * (rest - q[arm]))
            q[arm] = np.clip(q[arm] + dq, lo, hi)
        return q, pos_err


def top_down_pose(pos, yaw: float) -> pin.SE3:
    """TCP pose pointing straight down with the fingers closing along world direction (cos yaw, sin yaw, 0)."""
    z = np.array([0.0, 0.0, -1.0])
    y = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    x = np.cross(y, z)
    return pin.SE3(np.column_stack([x, y, z]), np.asarray(pos, float))
