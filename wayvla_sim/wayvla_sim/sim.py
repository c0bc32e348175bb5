"""``DualArmSim``: the simulated dual AR5-5 robot with one of the three tasks loaded (no ROS here).

Joint vectors are 16 long in CONVENTIONS.md order: 14 arm joints (rad), then the two gripper opening widths (m).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless offscreen rendering

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from wayvla_core.robots import dual_ar5_5 as robot  # noqa: E402
from wayvla_sim.model import CAMERAS, scene_xml  # noqa: E402
from wayvla_sim.tasks import TASKS, Task, make_task  # noqa: E402

__all__ = ["DualArmSim", "TASKS", "CAMERAS"]

SETTLE_S = 0.25  # objects drop ~1 mm onto the table at reset; let them come to rest before the episode starts


class DualArmSim:
    """MuJoCo scene of the two arms + one task. One compiled model per task (cached); ``reset`` switches."""

    def __init__(self, image_size: int = 224, cameras=CAMERAS) -> None:
        if int(image_size) < 16:
            raise ValueError(f"image_size must be >= 16 pixels, got {image_size}")
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; available: {list(CAMERAS)}")
        self.image_size = int(image_size)
        self.cameras = tuple(cameras)
        self.joint_names: list[str] = list(robot.ALL_JOINT_NAMES)
        self.lo, self.hi = robot.all_position_limits()
        self._models: dict[str, tuple[mujoco.MjModel, Task]] = {}
        self._renderer: mujoco.Renderer | None = None
        self.model: mujoco.MjModel
        self.data: mujoco.MjData
        self.task: Task
        self.seed = 0
        self.reset(next(iter(TASKS)), 0)

    # --- episode -----------------------------------------------------------------------------------------------
    def reset(self, task: str, seed: int) -> str:
        """Load ``task`` with the initial state drawn from ``seed``; returns the instruction."""
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
        if task not in self._models:
            t = make_task(task)
            self._models[task] = (mujoco.MjModel.from_xml_string(scene_xml(t.objects_xml(), self.image_size)), t)
        model, self.task = self._models[task]
        if getattr(self, "model", None) is not model:
            self.model = model
            self.data = mujoco.MjData(model)
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._arm_qadr = np.array([m.joint(n).qposadr[0] for n in robot.JOINT_NAMES])
        self._arm_dadr = np.array([m.joint(n).dofadr[0] for n in robot.JOINT_NAMES])
        self._grip_tendons = np.array([m.tendon(f"{s}_gripper_width").id for s in robot.ARM_SIDES])
        self._act = np.array([m.actuator(n).id for n in self.joint_names])
        home = robot.home_configuration()
        d.qpos[self._arm_qadr] = home[:14]
        for s, w in zip(robot.ARM_SIDES, home[14:], strict=True):
            for k in "ab":
                d.qpos[m.joint(f"{s}_finger_{k}_joint").qposadr[0]] = w / 2
        self.seed = int(seed)
        self.task.randomize(m, d, np.random.default_rng(self.seed))
        d.ctrl[self._act] = home
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, int(round(SETTLE_S / m.opt.timestep)))
        d.time = 0.0
        return self.task.instruction

    @property
    def dt(self) -> float:
        """Physics step, s."""
        return float(self.model.opt.timestep)

    @property
    def time(self) -> float:
        """Simulated time since reset, s."""
        return float(self.data.time)

    @property
    def steps_per_control(self) -> int:
        """Physics steps per 30 Hz control step."""
        return int(round((1.0 / 30.0) / self.dt))

    # --- command / state ---------------------------------------------------------------------------------------
    def set_command(self, q_target: np.ndarray) -> int:
        """Position targets for all 16 joints (rad, gripper widths m). Clamps to the limits; returns #clamped."""
        q = np.asarray(q_target, dtype=float).reshape(-1)
        if q.shape[0] != len(self.joint_names):
            raise ValueError(f"command must have {len(self.joint_names)} entries ({', '.join(self.joint_names)}), "
                             f"got {q.shape[0]}")
        if not np.all(np.isfinite(q)):
            bad = [self.joint_names[i] for i in np.flatnonzero(~np.isfinite(q))]
            raise ValueError(f"command has non-finite entries for {bad}")
        qc = np.clip(q, self.lo, self.hi)
        self.data.ctrl[self._act] = qc
        return int(np.count_nonzero(qc != q))

    def command(self) -> np.ndarray:
        """The current (clamped) position targets, (16,)."""
        return self.data.ctrl[self._act].copy()

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        mujoco.mj_step(self.model, self.data, int(n))

    def joint_positions(self) -> np.ndarray:
        """(16,): arm joints (rad), then gripper opening widths (m)."""
        return np.concatenate([self.data.qpos[self._arm_qadr], self.data.ten_length[self._grip_tendons]])

    def joint_velocities(self) -> np.ndarray:
        """(16,): arm joint velocities (rad/s), then gripper width rates (m/s)."""
        return np.concatenate([self.data.qvel[self._arm_dadr], self.data.ten_velocity[self._grip_tendons]])

    def tcp_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of ``side``'s TCP site."""
        s = self.data.site(f"{side}_tcp")
        return s.xpos.copy(), s.xmat.reshape(3, 3).copy()

    # --- sensing -----------------------------------------------------------------------------------------------
    def render(self, camera: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of ``camera``."""
        if camera not in self.cameras:
            raise ValueError(f"unknown camera {camera!r}; this sim renders {list(self.cameras)}")
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def success(self) -> bool:
        return bool(self.task.success(self.model, self.data))

    def stages(self) -> dict[str, bool]:
        """The task's sub-goals met now (``Task.stages``)."""
        return self.task.stages(self.model, self.data)

    def tcp_distances(self) -> dict[str, float]:
        """Per target object: distance from its centre to the nearer TCP, m (how close a grasp came)."""
        tcps = [self.data.site(f"{s}_tcp").xpos for s in robot.ARM_SIDES]
        return {obj: float(min(np.linalg.norm(self.data.body(obj).xpos - t) for t in tcps))
                for obj in self.task.targets()}

    def arm_object_distances(self) -> dict[str, dict[str, float]]:
        """Per arm, the distance from its TCP to each scene object's centre, m (targets and distractors alike)."""
        return {s: {obj: float(np.linalg.norm(self.data.body(obj).xpos - self.data.site(f"{s}_tcp").xpos))
                    for obj in self.task.scene_objects()} for s in robot.ARM_SIDES}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
