"""Wall-clock pacing of the simulator, command merging and render scheduling (no ROS in here).

`SimRunner` owns a `DualArmSim` and a physics thread that keeps simulated time at
`real_time_factor` x wall-clock time. Every physics step runs under one lock, so commands and
resets (from ROS callbacks) interleave between steps. Joint states and camera frames are due on
the SIMULATED clock (at real_time_factor 1 that is wall-clock too). Frames are rendered in a
separate thread from a snapshot of the state, so a slow render delays only that frame, never
the physics. If the machine cannot keep up, the runner falls behind by at most `max_lag_s` and
then drops the backlog instead of sprinting; the achieved factor is measured and reported.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from wayvla_core.robots import dual_ar5_5 as robot

CONTROL_HZ = 30.0  # task step budgets count 30 Hz control steps (paper §5)

JointStateCallback = Callable[[float, np.ndarray, np.ndarray], None]  # (clock s, q (16,), dq (16,))
ImageCallback = Callable[[str, float, np.ndarray], None]  # (camera, clock s, (H, W, 3) uint8)


@dataclass
class Counters:
    """What the bridge did with its input; reported by /sim/task_status."""

    commands_accepted: int = 0
    commands_rejected: int = 0
    targets_clamped: int = 0  # joint targets outside the limits, moved onto them
    frames_rendered: int = 0
    frames_dropped: int = 0  # frames skipped because the renderer was still busy with the previous one
    lag_resets: int = 0  # times the physics fell more than max_lag_s behind and dropped the backlog

    def summary(self) -> str:
        return " ".join(f"{k}={v}" for k, v in self.__dict__.items())


@dataclass
class RateMeter:
    """Achieved real-time factor over a sliding window of (wall, sim) samples."""

    window_s: float = 2.0
    samples: deque = field(default_factory=deque)

    def add(self, wall: float, sim: float) -> None:
        self.samples.append((wall, sim))
        while len(self.samples) > 2 and wall - self.samples[0][0] > self.window_s:
            self.samples.popleft()

    def clear(self) -> None:
        self.samples.clear()

    def factor(self) -> float:
        if len(self.samples) < 2:
            return float("nan")
        (w0, s0), (w1, s1) = self.samples[0], self.samples[-1]
        return (s1 - s0) / (w1 - w0) if w1 > w0 else float("nan")


class Pacer:
    """Simulated-time target for a wall-clock instant: anchor + (wall - wall_anchor) * factor."""

    def __init__(self, factor: float, max_lag_s: float = 0.25) -> None:
        if factor <= 0:
            raise ValueError(f"real-time factor must be > 0, got {factor}")
        self.factor = factor
        self.max_lag_s = max_lag_s
        self.anchor(0.0, 0.0)

    def anchor(self, wall: float, sim: float) -> None:
        self.wall0, self.sim0 = wall, sim

    def target(self, wall: float) -> float:
        return self.sim0 + (wall - self.wall0) * self.factor

    def steps_due(self, wall: float, sim: float, dt: float) -> int:
        """Physics steps to run now; re-anchors (returns -1) if more than max_lag_s behind."""
        behind = self.target(wall) - sim
        if behind > self.max_lag_s:
            self.anchor(wall, sim)
            return -1
        return max(0, int(behind / dt + 1e-9))

    def wall_at(self, sim: float) -> float:
        return self.wall0 + (sim - self.sim0) / self.factor


class Schedule:
    """Events every `period` s of simulated time, starting at `start`."""

    def __init__(self, period: float, start: float = 0.0) -> None:
        self.period = period
        self.next = start

    def due(self, t: float) -> bool:
        """True (once) when t has reached the next event; skips missed events instead of bursting."""
        if t + 1e-9 < self.next:
            return False
        self.next += self.period * max(1, int((t - self.next) / self.period + 1e-9) + 1)
        return True


class MirrorRenderer:
    """Renders from a second simulator instance that copies the physics state, outside the lock.

    `capture` (under the lock, microseconds) copies MuJoCo's integration state; `render` (render
    thread, no lock) loads it into the mirror, runs forward kinematics and renders there. The
    mirror is built and reset lazily in the render thread, which then owns its GL context.
    """

    def __init__(self, make_sim: Callable[[], object]) -> None:
        import mujoco  # only the sim side of the package touches MuJoCo

        self._mj = mujoco
        self._make_sim = make_sim
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.sim = None
        self._scene: tuple[str, int, int] | None = None  # (task, seed, generation) the mirror holds
        self._state: np.ndarray | None = None  # the snapshot loaded into the mirror

    def capture(self, src: object) -> np.ndarray:
        m, d = src.model, src.data
        state = np.empty(self._mj.mj_stateSize(m, self._spec))
        self._mj.mj_getState(m, d, state, self._spec)
        return state

    def render(self, scene: tuple[str, int, int], state: np.ndarray, camera: str) -> np.ndarray:
        if self.sim is None:
            self.sim = self._make_sim()
        if self._scene != scene:
            self.sim.reset(scene[0], scene[1])  # tasks may add their own objects: load the same scene
            self._scene = scene
            self._state = None
        if state is not self._state:  # cameras of one instant share one forward pass
            m, d = self.sim.model, self.sim.data
            if state.size != self._mj.mj_stateSize(m, self._spec):
                raise RuntimeError(f"mirror scene {scene[:2]} does not match the physics state ({state.size} values)")
            self._mj.mj_setState(m, d, state, self._spec)
            self._mj.mj_forward(m, d)
            self._state = state
        return self.sim.render(camera)

    def close(self) -> None:
        """Free the GL context; call from the thread that rendered (EGL contexts are bound to it)."""
        if self.sim is not None:
            self.sim.close()
            self.sim = None
            self._scene = None


class SimRunner:
    """The simulator played in real time, with thread-safe commands, resets and status."""

    def __init__(self, sim: object, *, real_time_factor: float = 1.0, joint_state_hz: float = 100.0,
                 camera_hz: dict[str, float] | None = None, on_joint_state: JointStateCallback | None = None,
                 on_image: ImageCallback | None = None, renderer: MirrorRenderer | None = None,
                 max_lag_s: float = 0.25) -> None:
        self.sim = sim
        self.names: list[str] = list(sim.joint_names)
        if tuple(self.names) != robot.ALL_JOINT_NAMES:
            raise ValueError(f"simulator joints {self.names} differ from the robot description's "
                             f"{list(robot.ALL_JOINT_NAMES)}")
        self.index = {n: i for i, n in enumerate(self.names)}
        self.lo, self.hi = robot.all_position_limits()
        self.counters = Counters()
        self.rate = RateMeter()
        self.pacer = Pacer(real_time_factor, max_lag_s)
        self.joint_state_hz = joint_state_hz
        self.camera_hz = dict(camera_hz or {})
        self.on_joint_state = on_joint_state
        self.on_image = on_image
        self.renderer = renderer
        self.lock = threading.RLock()
        self._stop = threading.Event()
        self._frame_ready = threading.Condition()
        self._warm = threading.Event()
        # The next frame to render: ((task, seed, generation), clock, cameras, state); newest wins.
        self._pending: tuple[tuple[str, int, int], float, list[str], np.ndarray] | None = None
        self.render_error = ""  # last failure of the render / physics thread, reported by the node
        self.physics_error = ""
        self._generation = 0
        self._threads: list[threading.Thread] = []
        self.task = ""
        self.seed = 0
        self.instruction = ""
        self.target = np.zeros(len(self.names))
        self._t_reset = 0.0  # sim.time right after the last reset
        self._checked_step = -1  # the last control step whose success was checked
        self.first_success_step: int | None = None  # when the success check first held since the reset
        self._clock_base = 0.0  # simulated seconds before the last reset: the clock never runs backwards

    # ------------------------------------------------------------------ control (any thread)
    def reset(self, task: str, seed: int) -> str:
        """Reset to (task, seed) and hold the initial pose; returns the instruction. ValueError on a bad task."""
        with self.lock:
            clock = self.clock()
            instruction = self.sim.reset(task, seed)  # raises ValueError on an unknown task: state unchanged
            self._clock_base = clock
            self._t_reset = self.sim.time
            self._checked_step, self.first_success_step = -1, None
            self.task, self.seed, self.instruction = task, seed, instruction
            self.target = np.clip(self.sim.command(), self.lo, self.hi)  # hold the task's initial pose
            self.sim.set_command(self.target)
            self._generation += 1
            self._schedules = self._make_schedules()
            self.pacer.anchor(time.monotonic(), self.sim.time)
            self.rate.clear()
        return instruction

    def command(self, indices: np.ndarray, positions: np.ndarray) -> int:
        """Set the targets of joints `indices` (others keep theirs); returns how many were clamped."""
        with self.lock:
            clipped = np.clip(positions, self.lo[indices], self.hi[indices])
            n_clamped = int(np.count_nonzero(clipped != positions))
            self.target[indices] = clipped
            self.sim.set_command(self.target)
            self.counters.commands_accepted += 1
            self.counters.targets_clamped += n_clamped
        return n_clamped

    def reject(self) -> None:
        with self.lock:
            self.counters.commands_rejected += 1

    def clock(self) -> float:
        """Simulated seconds since the runner started, monotonic across resets."""
        return self._clock_base + self.sim.time - self._t_reset

    def status(self) -> dict:
        with self.lock:
            t = self.sim.time - self._t_reset
            return {"task": self.task, "seed": self.seed, "success": bool(self.sim.success()),
                    "first_success_step": self.first_success_step, "steps": int(t * CONTROL_HZ + 1e-6),
                    "step_budget": int(self.sim.task.step_budget),
                    "sim_time": t, "instruction": self.instruction, "real_time_factor": self.rate.factor(),
                    "counters": Counters(**self.counters.__dict__)}

    # ------------------------------------------------------------------ threads
    def warm_up(self, timeout: float = 60.0) -> None:
        """Start the render thread and wait until it has built its mirror and rendered every camera once
        (GL context, scene compile: ~1 s on a busy machine), so frames are on time from the start and a
        shutdown never waits on a half-built GL context."""
        if not self.task:
            raise RuntimeError("call reset(task, seed) before warm_up() / start()")
        if self.renderer is None or not self.camera_hz or any(t.name == "sim-render" for t in self._threads):
            return
        thread = threading.Thread(target=self._render_loop, name="sim-render", daemon=True)
        self._threads.append(thread)
        thread.start()
        if not self._warm.wait(timeout):
            raise RuntimeError(f"the renderer did not start within {timeout:.0f} s")

    def start(self) -> None:
        """Warm up the renderer, then start the physics thread."""
        self.warm_up()
        with self.lock:
            self.pacer.anchor(time.monotonic(), self.sim.time)
        thread = threading.Thread(target=self._physics_loop, name="sim-physics", daemon=True)
        self._threads.append(thread)
        thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        with self._frame_ready:
            self._frame_ready.notify_all()
        for t in self._threads:
            t.join(timeout)

    def _make_schedules(self) -> dict[str, Schedule]:
        s = {"joint_states": Schedule(1.0 / self.joint_state_hz, self.sim.time)}
        s.update({cam: Schedule(1.0 / hz, self.sim.time) for cam, hz in self.camera_hz.items()})
        return s

    def _physics_loop(self) -> None:
        while not self._stop.is_set():
            try:
                wake = self._physics_tick()
            except Exception as e:  # noqa: BLE001 - keep the robot alive; the node reports the error
                self.physics_error = f"{type(e).__name__}: {e}"
                wake = time.monotonic() + 0.1
            self._stop.wait(max(0.0, wake - time.monotonic()))

    def _physics_tick(self) -> float:
        """Run the physics steps that are due; returns the wall-clock time of the next one."""
        with self.lock:
            dt = self.sim.dt
            n = self.pacer.steps_due(time.monotonic(), self.sim.time, dt)
            if n < 0:
                self.counters.lag_resets += 1
                n = 0
            for _ in range(n):
                self.sim.step(1)
                self._emit()
            sim_now = self.sim.time
            step = int((sim_now - self._t_reset) * CONTROL_HZ + 1e-6)
            if n and self.first_success_step is None and step != self._checked_step and self.task:
                # latched once per control step, so a verdict polled later still says when the task was solved
                self._checked_step = step
                if self.sim.success():
                    self.first_success_step = step
            self.rate.add(time.monotonic(), sim_now)
            return self.pacer.wall_at(sim_now + dt)

    def _emit(self) -> None:
        """After a physics step (lock held): publish what is due."""
        t, clock = self.sim.time, self.clock()
        if self._schedules["joint_states"].due(t) and self.on_joint_state is not None:
            self.on_joint_state(clock, self.sim.joint_positions(), self.sim.joint_velocities())
        cams = [c for c in self.camera_hz if self._schedules[c].due(t)]
        if cams and self.renderer is not None:
            state = self.renderer.capture(self.sim)
            with self._frame_ready:
                if self._pending is not None:
                    self.counters.frames_dropped += len(self._pending[2])
                    cams = sorted(set(cams) | set(self._pending[2]))
                self._pending = ((self.task, self.seed, self._generation), clock, cams, state)
                self._frame_ready.notify()

    def _render_loop(self) -> None:
        try:
            try:
                with self.lock:
                    scene, state = (self.task, self.seed, self._generation), self.renderer.capture(self.sim)
                for cam in self.camera_hz:
                    self.renderer.render(scene, state, cam)
            except Exception as e:  # noqa: BLE001 - reported by the node; later frames retry
                self.render_error = f"warm-up: {type(e).__name__}: {e}"
            finally:
                self._warm.set()
            self._render_frames()
        finally:
            self.renderer.close()

    def _render_frames(self) -> None:
        while not self._stop.is_set():
            with self._frame_ready:
                while self._pending is None and not self._stop.is_set():
                    self._frame_ready.wait(0.5)
                if self._stop.is_set():
                    return
                scene, clock, cams, state = self._pending
                self._pending = None
            for cam in cams:
                try:
                    rgb = self.renderer.render(scene, state, cam)
                except Exception as e:  # noqa: BLE001 - a failed frame must not end the render thread
                    self.render_error = f"{cam}: {e}"
                    continue
                if scene[2] == self._generation and self.on_image is not None:  # drop frames from before a reset
                    self.counters.frames_rendered += 1
                    self.on_image(cam, clock, rgb)
