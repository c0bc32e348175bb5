"""Synthetic demonstration bags in exactly the CONVENTIONS.md layout, written with rosbags (test helper)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

NAMES = [f"{a}_joint_{i}" for a in ("left", "right") for i in range(1, 8)] + ["left_gripper", "right_gripper"]
CAMERAS = ("external", "left_wrist", "right_wrist")


def synthetic_commands(n_steps: int, seed: int = 0) -> np.ndarray:
    """(N, 16) commanded joints: piecewise linear through random knots; left closes at 1/3, right at 1/2."""
    rng = np.random.default_rng(seed)
    knots = np.unique(np.concatenate([[0], rng.choice(np.arange(5, n_steps - 5), 6, replace=False), [n_steps - 1]]))
    vals = rng.uniform(-1, 1, size=(len(knots), 14))
    t = np.arange(n_steps)
    q = np.stack([np.interp(t, knots, vals[:, j]) for j in range(14)], axis=1)
    grip = np.full((n_steps, 2), 0.085)
    grip[n_steps // 3 :, 0] = 0.0
    grip[n_steps // 2 :, 1] = 0.01
    return np.concatenate([q, grip], axis=1)


def frame_color(k: int) -> tuple[int, int, int]:
    """RGB color that identifies image number k (robust to JPEG)."""
    return (10 * (k % 25), 100, 200 - 5 * (k % 30))


def write_episode_bag(out: Path, task: str = "pick", seed: int = 0, n_steps: int = 90, hz: float = 30.0,
                      image_hw: tuple[int, int] = (48, 64), instruction: str = "pick up the pepper") -> Path:
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    path = Path(out) / f"{task}_{seed:04d}"
    cmds = synthetic_commands(n_steps, seed)
    t0 = 100.0  # start away from zero so that header stamps are non-zero
    msgs: list[tuple[float, str, str, object]] = []

    def header(t: float, frame: str = ""):
        sec = int(np.floor(t))
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int((t - sec) * 1e9)),
                                        frame_id=frame)

    def js(t: float, pos: np.ndarray, perm: np.ndarray):
        return T["sensor_msgs/msg/JointState"](header=header(t), name=[NAMES[i] for i in perm],
                                               position=np.asarray(pos, np.float64)[perm],
                                               velocity=np.zeros(0), effort=np.zeros(0))

    rev = np.arange(16)[::-1].copy()  # joint states on the wire in reverse order: the loader must match names
    ident = np.arange(16)
    msgs.append((t0, "/wayvla/instruction", "std_msgs/msg/String", T["std_msgs/msg/String"](data=instruction)))
    for k in range(n_steps):  # command k at t0 + k/hz + 1 ms, after the joint state at that tick
        msgs.append((t0 + k / hz + 1e-3, "/wayvla/joint_command", "sensor_msgs/msg/JointState", js(0, cmds[k], ident)))
    for k in range(int(n_steps / hz * 100) + 1):  # measured state at 100 Hz lags the command by ~one step
        t = t0 + k / 100
        step = min(max(int(np.floor((t - t0) * hz)) - 1, 0), n_steps - 1)
        msgs.append((t, "/joint_states", "sensor_msgs/msg/JointState", js(t, cmds[step] + 1e-3, rev)))
    for ci, cam in enumerate(CAMERAS):
        for k in range(int(n_steps / hz * 10) + 1):
            t = t0 + k / 10 + 1e-4 * ci
            img = np.zeros((*image_hw, 3), np.uint8)
            img[:] = frame_color(k)
            ok, buf = cv2.imencode(".jpg", img[..., ::-1].copy())
            msg = T["sensor_msgs/msg/CompressedImage"](header=header(t, cam), format="rgb8; jpeg compressed bgr8",
                                                       data=np.frombuffer(buf.tobytes(), np.uint8))
            msgs.append((t, f"/camera/{cam}/image_raw/compressed", "sensor_msgs/msg/CompressedImage", msg))
    # Commands carry their stamp in the header too.
    fixed = []
    for t, topic, typ, msg in msgs:
        if topic == "/wayvla/joint_command":
            msg = js(t, np.asarray(msg.position), ident)
        fixed.append((t, topic, typ, msg))
    fixed.sort(key=lambda m: m[0])
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for _, topic, typ, _ in fixed:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
        for t, topic, typ, msg in fixed:
            w.write(conns[topic], int(t * 1e9), ts.serialize_cdr(msg, typ))
    (path / "episode.json").write_text(json.dumps({"task": task, "seed": seed, "success": True,
                                                   "instruction": instruction, "control_hz": hz,
                                                   "steps": n_steps}))
    return path


