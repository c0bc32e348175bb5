"""ROS <-> numpy conversions for joint states and camera images.

Joint states and commands are matched by joint NAME, never by position in the message, so a
message may carry a subset of the joints or list them in any order. Images are `rgb8` (H, W, 3)
uint8 arrays; compressed images are JPEG (what `image_transport`'s compressed plugin sends).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import Header

from wayvla_core import images

# Bytes per pixel of the encodings we read; others are refused with a message naming them.
_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


class ConversionError(ValueError):
    """A message cannot be turned into arrays (bad names, lengths, values or encoding)."""


def stamp_from_seconds(t: float) -> Time:
    sec, nanosec = divmod(int(round(t * 1e9)), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def seconds_from_stamp(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def header(stamp: Time | float, frame_id: str = "") -> Header:
    return Header(stamp=stamp if isinstance(stamp, Time) else stamp_from_seconds(stamp), frame_id=frame_id)


# ----------------------------------------------------------------------------------------- joints
def joint_state_msg(names: Sequence[str], position: np.ndarray, velocity: np.ndarray | None = None,
                    stamp: Time | float = 0.0, effort: np.ndarray | None = None) -> JointState:
    """A JointState with `names` and the given arrays (rad / m, rad/s / m/s)."""
    msg = JointState(header=header(stamp), name=list(names))
    msg.position = np.asarray(position, dtype=np.float64).tolist()
    if velocity is not None:
        msg.velocity = np.asarray(velocity, dtype=np.float64).tolist()
    if effort is not None:
        msg.effort = np.asarray(effort, dtype=np.float64).tolist()
    return msg


def joint_targets(msg: JointState, index: Mapping[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into the joint vector `index` describes) and positions a joint command sets.

    A command may name any subset of the joints, in any order. Raises ConversionError on an
    empty command, unknown or repeated names, a position list whose length differs from the
    name list, or a non-finite position.
    """
    names = list(msg.name)
    position = np.asarray(msg.position, dtype=np.float64)
    if not names:
        raise ConversionError("joint command names no joints; fill JointState.name")
    if len(position) != len(names):
        raise ConversionError(f"joint command has {len(names)} names but {len(position)} positions; "
                              "give one position per name")
    unknown = [n for n in names if n not in index]
    if unknown:
        raise ConversionError(f"joint command names unknown joints {unknown}; known joints are {list(index)}")
    if len(set(names)) != len(names):
        raise ConversionError(f"joint command repeats a joint name: {names}")
    bad = [n for n, p in zip(names, position, strict=True) if not math.isfinite(p)]
    if bad:
        raise ConversionError(f"joint command has non-finite positions for {bad}")
    return np.array([index[n] for n in names], dtype=np.int64), position


def joint_positions(msg: JointState, names: Sequence[str]) -> np.ndarray:
    """Positions of `names` (in that order) from a JointState that carries at least those joints."""
    idx, pos = joint_targets(msg, {n: i for i, n in enumerate(msg.name)})  # validates the message itself
    by_name = dict(zip(msg.name, pos, strict=True))
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ConversionError(f"joint state lacks joints {missing}; it carries {list(msg.name)}")
    return np.array([by_name[n] for n in names], dtype=np.float64)


def joint_velocities(msg: JointState, names: Sequence[str]) -> np.ndarray:
    """Velocities of `names` from a JointState (ConversionError if it carries none or too few)."""
    if len(msg.velocity) != len(msg.name):
        raise ConversionError(f"joint state has {len(msg.name)} names but {len(msg.velocity)} velocities")
    by_name = dict(zip(msg.name, msg.velocity, strict=True))
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ConversionError(f"joint state lacks joints {missing}")
    return np.array([by_name[n] for n in names], dtype=np.float64)


# ----------------------------------------------------------------------------------------- images
def image_msg(rgb: np.ndarray, stamp: Time | float = 0.0, frame_id: str = "") -> Image:
    """An `rgb8` Image from an (H, W, 3) uint8 array."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ConversionError(f"expected an (H, W, 3) uint8 RGB array, got {rgb.shape} {rgb.dtype}")
    h, w, _ = rgb.shape
    msg = Image(header=header(stamp, frame_id), height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3)
    msg.data = np.ascontiguousarray(rgb).tobytes()  # bytes assign in ~0.03 ms; a numpy array takes ~15 ms
    return msg


def image_to_rgb(msg: Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an rgb8 / bgr8 / mono8 Image (row padding in `step` is handled)."""
    ch = _CHANNELS.get(msg.encoding)
    if ch is None:
        raise ConversionError(f"image encoding {msg.encoding!r} is not supported; use one of {list(_CHANNELS)}")
    if msg.step < msg.width * ch or len(msg.data) < msg.step * msg.height:
        raise ConversionError(f"image of {msg.width}x{msg.height} {msg.encoding} has step {msg.step} and "
                              f"{len(msg.data)} bytes; too few for its size")
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8)[: msg.step * msg.height].reshape(msg.height, msg.step)
    img = rows[:, : msg.width * ch].reshape(msg.height, msg.width, ch)
    if msg.encoding == "bgr8":
        img = img[..., ::-1]
    elif msg.encoding == "mono8":
        img = np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB array."""
    try:
        return images.encode_jpeg(rgb, quality)
    except ValueError as e:
        raise ConversionError(str(e)) from None


def decode_jpeg(data: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB from JPEG (or PNG) bytes."""
    try:
        return images.decode_jpeg(data)
    except ValueError as e:
        raise ConversionError(str(e)) from None


def compressed_image_msg(rgb: np.ndarray, stamp: Time | float = 0.0, frame_id: str = "",
                         quality: int = 90) -> CompressedImage:
    msg = CompressedImage(header=header(stamp, frame_id), format="rgb8; jpeg compressed bgr8")
    msg.data = encode_jpeg(rgb, quality)
    return msg


def compressed_image_to_rgb(msg: CompressedImage) -> np.ndarray:
    return decode_jpeg(msg.data)
