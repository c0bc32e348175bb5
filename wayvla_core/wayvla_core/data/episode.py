"""Load one demonstration episode bag (CONVENTIONS.md layout) into an `Episode`.

Control steps are the `/wayvla/joint_command` messages. For step t (command stamp τ_t) the episode holds the
latest `/joint_states` and the latest image of each camera stamped at or before τ_t (the earliest one if none
is); stamps are the message header stamps (simulated or hardware time), falling back to the bag's receive
time when a header stamp is zero. Joints are matched by name, so any order on the wire works.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wayvla_core.profiles import RobotProfile, get_profile

OBJECTS_FILE = "objects.json"  # beside a bag: the target objects' initial positions (wayvla-sim-demos)

JOINT_STATES = "/joint_states"
JOINT_COMMAND = "/wayvla/joint_command"
INSTRUCTION = "/wayvla/instruction"
_CAMERA_RE = re.compile(r"^/camera/(?P<name>[^/]+)/image_raw/compressed$")
_DIR_RE = re.compile(r"^(?P<task>.+)_(?P<seed>\d+)$")


@dataclass
class Episode:
    path: Path
    task: str
    seed: int
    instruction: str
    control_hz: float
    success: bool | None
    joint_names: tuple[str, ...]  # profile order: config joints, then grippers
    stamps: np.ndarray  # (N,) s, command stamps
    state: np.ndarray  # (N, action_dim) measured joints (rad) + gripper widths (m) at or before each step
    actions: np.ndarray  # (N, action_dim) commanded joints + gripper widths
    gripper_closed: np.ndarray  # (N, n_gripper) bool, from the commanded widths
    camera_names: tuple[str, ...] = ()
    image_index: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (N,) index into jpeg[camera]
    jpeg: dict[str, list[bytes]] = field(default_factory=dict)  # camera -> JPEG frames in stamp order

    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def name(self) -> str:
        return self.path.name


def _stamp(msg: object, log_ns: int) -> float:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is not None and (st.sec or st.nanosec):
        return st.sec + st.nanosec * 1e-9
    return log_ns * 1e-9


def _positions(msg: object, names: tuple[str, ...], path: Path) -> np.ndarray:
    index = {n: i for i, n in enumerate(msg.name)}
    missing = [n for n in names if n not in index]
    if missing:
        raise ValueError(f"{path}: JointState lacks joints {missing} (has {list(msg.name)})")
    pos = np.asarray(msg.position, dtype=np.float64)
    return pos[[index[n] for n in names]]


def _latest_at_or_before(stamps: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the last stamp <= each query (0 if none is)."""
    return np.clip(np.searchsorted(stamps, query, side="right") - 1, 0, None)


def is_episode_dir(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / "metadata.yaml").exists()


def load_episode(path: Path | str, profile: RobotProfile | str = "dual_arm", cameras: tuple[str, ...] | None = None
                 ) -> Episode:
    """Read an episode bag directory. ``cameras`` picks cameras (default: the profile's cameras found in the bag)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    profile = get_profile(profile) if isinstance(profile, str) else profile
    if not is_episode_dir(path):
        raise FileNotFoundError(f"{path} is not a rosbag2 episode directory (no metadata.yaml)")
    names = profile.joint_names
    info = json.loads((path / "episode.json").read_text()) if (path / "episode.json").exists() else {}
    cmd_t, cmd_q, js_t, js_q, instruction = [], [], [], [], None
    img_t: dict[str, list[float]] = {}
    img_b: dict[str, list[bytes]] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        wanted = []
        for c in reader.connections:
            m = _CAMERA_RE.match(c.topic)
            if c.topic in (JOINT_STATES, JOINT_COMMAND, INSTRUCTION):
                wanted.append(c)
            elif m and (cameras is None or m["name"] in cameras):
                wanted.append(c)
        for conn, log_ns, raw in reader.messages(connections=wanted):
            if conn.topic == INSTRUCTION:
                instruction = reader.deserialize(raw, conn.msgtype).data
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            t = _stamp(msg, log_ns)
            if conn.topic == JOINT_COMMAND:
                cmd_t.append(t)
                cmd_q.append(_positions(msg, names, path))
            elif conn.topic == JOINT_STATES:
                js_t.append(t)
                js_q.append(_positions(msg, names, path))
            else:
                cam = _CAMERA_RE.match(conn.topic)["name"]
                img_t.setdefault(cam, []).append(t)
                img_b.setdefault(cam, []).append(bytes(msg.data))
    if not cmd_t:
        raise ValueError(f"{path}: no {JOINT_COMMAND} messages, so the episode has no control steps")
    if not js_t:
        raise ValueError(f"{path}: no {JOINT_STATES} messages")
    order = np.argsort(cmd_t, kind="stable")
    stamps = np.asarray(cmd_t)[order]
    actions = np.stack(cmd_q)[order]
    js_order = np.argsort(js_t, kind="stable")
    state = np.stack(js_q)[js_order][_latest_at_or_before(np.asarray(js_t)[js_order], stamps)]
    if cameras is None:
        extra = sorted(set(img_t) - set(profile.camera_names))
        cams = tuple(c for c in profile.camera_names if c in img_t) + tuple(extra)
    else:
        missing = [c for c in cameras if c not in img_t]
        if missing:
            raise ValueError(f"{path}: no images for cameras {missing} (found {sorted(img_t)})")
        cams = tuple(cameras)
    image_index, jpeg = {}, {}
    for cam in cams:
        o = np.argsort(img_t[cam], kind="stable")
        jpeg[cam] = [img_b[cam][i] for i in o]
        image_index[cam] = _latest_at_or_before(np.asarray(img_t[cam])[o], stamps).astype(np.int64)
    m = _DIR_RE.match(path.name)
    return Episode(
        path=path,
        task=str(info.get("task", m["task"] if m else path.name)),
        seed=int(info.get("seed", int(m["seed"]) if m else 0)),
        instruction=instruction if instruction is not None else str(info.get("instruction", "")),
        control_hz=float(info.get("control_hz", profile.control_hz)),
        success=info.get("success"),
        joint_names=names,
        stamps=stamps,
        state=state,
        actions=actions,
        gripper_closed=profile.gripper_closed(actions[:, profile.n_config :]),
        camera_names=cams,
        image_index=image_index,
        jpeg=jpeg,
    )


def find_episodes(root: Path | str) -> list[Path]:
    """Episode bag directories directly under ``root`` (or ``root`` itself if it is one), sorted by name."""
    root = Path(root)
    if is_episode_dir(root):
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a directory")
    return sorted(p for p in root.iterdir() if is_episode_dir(p))
