"""Write demonstration episodes as rosbag2 (MCAP) bags in the layout of CONVENTIONS.md.

One directory per episode, `<out>/<task>_<seed:04d>/`, holding the bag files and `episode.json`.
The bag carries exactly what the real robot gives (joint states, JPEG camera images, the
instruction, the commanded joints), serialized as CDR with the ROS 2 Jazzy definitions, so a
bag recorded on hardware (`ros2 bag record -s mcap` of the same topics) trains unchanged.
Stamps are simulated time: in the headers and as the bag's receive timestamps.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from wayvla_core.images import encode_jpeg
from wayvla_sim.model import CAMERAS

JOINT_STATES = "/joint_states"
JOINT_COMMAND = "/wayvla/joint_command"
INSTRUCTION = "/wayvla/instruction"


def camera_topic(camera: str) -> str:
    return f"/camera/{camera}/image_raw/compressed"


TOPIC_TYPES = {
    JOINT_STATES: "sensor_msgs/msg/JointState",
    **{camera_topic(c): "sensor_msgs/msg/CompressedImage" for c in CAMERAS},
    INSTRUCTION: "std_msgs/msg/String",
    JOINT_COMMAND: "sensor_msgs/msg/JointState",
}

_ZERO = QosTime(sec=0, nsec=0)
_INF = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)  # rmw "infinite" duration, as `ros2 bag` writes it


def _qos(reliability: QosReliability, durability: QosDurability, depth: int) -> Qos:
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=reliability, durability=durability,
               deadline=_INF, lifespan=_INF, liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=_INF,
               avoid_ros_namespace_conventions=False)


# What the publishers offer on the robot (wayvla_ros.qos): sensors best effort, instruction latched.
_SENSOR_QOS = _qos(QosReliability.BEST_EFFORT, QosDurability.VOLATILE, 5)
_TOPIC_QOS = {INSTRUCTION: _qos(QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, 1),
              JOINT_COMMAND: _qos(QosReliability.RELIABLE, QosDurability.VOLATILE, 10)}


def episode_dir(out: Path | str, task: str, seed: int) -> Path:
    return Path(out) / f"{task}_{seed:04d}"


@dataclass
class EpisodeInfo:
    """`episode.json` beside the bag files."""

    task: str
    seed: int
    success: bool
    instruction: str
    control_hz: float
    steps: int
    takeover: dict | None = None  # a takeover demo: the policy that ran first and for how many control steps
    detours: list | None = None  # a perturbed demo: each arm's place offset [dx, dy] m, or None (scripted.Detours)
    grasp_detours: list | None = None  # the same for each arm's approach to its object


def _ns(t: float) -> int:
    return int(round(t * 1e9))


class EpisodeBagWriter:
    """Context manager writing one episode bag; `write_*` take simulated time in seconds."""

    def __init__(self, path: Path | str, joint_names: Sequence[str], jpeg_quality: int = 90) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists; remove it or choose another --out directory")
        self.joint_names = list(joint_names)
        self.jpeg_quality = jpeg_quality
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.counts = dict.fromkeys(TOPIC_TYPES, 0)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._conns: dict = {}

    def __enter__(self) -> EpisodeBagWriter:
        self._writer.open()
        for topic, msgtype in TOPIC_TYPES.items():
            self._conns[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self.ts, offered_qos_profiles=[_TOPIC_QOS.get(topic, _SENSOR_QOS)])
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._writer.close()

    # ---------------------------------------------------------------- message builders
    def _header(self, t: float, frame_id: str = ""):  # noqa: ANN202 - rosbags dataclass
        sec, nanosec = divmod(_ns(t), 1_000_000_000)
        stamp = self.ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return self.ts.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _write(self, topic: str, t: float, msg: object) -> None:
        data = self.ts.serialize_cdr(msg, TOPIC_TYPES[topic])
        self._writer.write(self._conns[topic], _ns(t), data)
        self.counts[topic] += 1

    def _joint_state(self, t: float, position: np.ndarray, velocity: np.ndarray | None) -> object:
        empty = np.zeros(0, dtype=np.float64)
        return self.ts.types["sensor_msgs/msg/JointState"](
            header=self._header(t), name=self.joint_names, position=np.asarray(position, dtype=np.float64),
            velocity=empty if velocity is None else np.asarray(velocity, dtype=np.float64), effort=empty)

    # ---------------------------------------------------------------- topics
    def write_joint_state(self, t: float, position: np.ndarray, velocity: np.ndarray) -> None:
        self._write(JOINT_STATES, t, self._joint_state(t, position, velocity))

    def write_command(self, t: float, position: np.ndarray) -> None:
        self._write(JOINT_COMMAND, t, self._joint_state(t, position, None))

    def write_instruction(self, t: float, text: str) -> None:
        self._write(INSTRUCTION, t, self.ts.types["std_msgs/msg/String"](data=text))

    def write_image(self, t: float, camera: str, rgb: np.ndarray) -> None:
        msg = self.ts.types["sensor_msgs/msg/CompressedImage"](
            header=self._header(t, f"{camera}_camera"), format="rgb8; jpeg compressed bgr8",
            data=np.frombuffer(encode_jpeg(rgb, self.jpeg_quality), dtype=np.uint8))
        self._write(camera_topic(camera), t, msg)


def write_episode_json(directory: Path | str, info: EpisodeInfo) -> Path:
    path = Path(directory) / "episode.json"
    d = asdict(info)
    for key in ("takeover", "detours", "grasp_detours"):  # absent from a plain scripted demo: the original format
        if d[key] is None:
            del d[key]
    path.write_text(json.dumps(d, indent=2) + "\n")
    return path
