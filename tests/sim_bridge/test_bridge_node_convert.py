"""wayvla_ros.convert: joint commands by name (subsets, any order, clear errors), images with row padding and
other encodings, JPEG round trips, stamps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sensor_msgs.msg import Image, JointState

from wayvla_ros.convert import (
    ConversionError,
    compressed_image_msg,
    compressed_image_to_rgb,
    image_msg,
    image_to_rgb,
    joint_positions,
    joint_state_msg,
    joint_targets,
    joint_velocities,
    seconds_from_stamp,
    stamp_from_seconds,
)

INDEX = {n: i for i, n in enumerate(["a", "b", "c", "d"])}


def test_joint_targets_by_name_in_any_order() -> None:
    idx, pos = joint_targets(JointState(name=["d", "a"], position=[0.4, 0.1]), INDEX)
    assert idx.tolist() == [3, 0] and pos.tolist() == [0.4, 0.1]


@pytest.mark.parametrize(("msg", "says"), [
    (JointState(name=["a", "zz"], position=[0.0, 0.0]), "unknown joints ['zz']"),
    (JointState(name=["a", "b"], position=[0.0]), "2 names but 1 positions"),
    (JointState(name=["a"], position=[math.nan]), "non-finite positions for ['a']"),
    (JointState(name=["a", "a"], position=[0.0, 1.0]), "repeats"),
    (JointState(), "names no joints"),
])
def test_joint_targets_reject_bad_commands_with_the_reason(msg: JointState, says: str) -> None:
    with pytest.raises(ConversionError, match=r".*" + says.replace("[", r"\[").replace("]", r"\]")):
        joint_targets(msg, INDEX)


def test_joint_state_round_trip_and_lookup() -> None:
    msg = joint_state_msg(["c", "a", "b"], np.array([3.0, 1.0, 2.0]), np.array([0.3, 0.1, 0.2]), stamp=12.25)
    assert joint_positions(msg, ["a", "b", "c"]).tolist() == [1.0, 2.0, 3.0]
    assert joint_velocities(msg, ["b"]).tolist() == [0.2]
    assert seconds_from_stamp(msg.header.stamp) == pytest.approx(12.25)
    with pytest.raises(ConversionError, match="lacks joints"):
        joint_positions(msg, ["a", "q"])


def test_stamp_never_overflows_nanoseconds() -> None:
    s = stamp_from_seconds(1.9999999999)
    assert s.nanosec <= 999_999_999 and seconds_from_stamp(s) == pytest.approx(2.0, abs=1e-9)


def test_images_rgb_padded_bgr_mono_and_jpeg() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (5, 7, 3), dtype=np.uint8)
    msg = image_msg(rgb, 1.5, "cam")
    assert (msg.encoding, msg.height, msg.width, msg.step, msg.header.frame_id) == ("rgb8", 5, 7, 21, "cam")
    assert np.array_equal(image_to_rgb(msg), rgb)
    padded = Image(height=5, width=7, encoding="bgr8", step=24,
                   data=np.pad(rgb[..., ::-1].reshape(5, 21), ((0, 0), (0, 3))).tobytes())
    assert np.array_equal(image_to_rgb(padded), rgb)
    mono = Image(height=2, width=2, encoding="mono8", step=2, data=bytes([0, 50, 100, 150]))
    assert image_to_rgb(mono)[1, 1].tolist() == [150, 150, 150]
    with pytest.raises(ConversionError, match="16UC1"):
        image_to_rgb(Image(height=1, width=1, encoding="16UC1", step=2, data=b"\0\0"))
    with pytest.raises(ConversionError, match="too few"):
        image_to_rgb(Image(height=2, width=2, encoding="rgb8", step=6, data=b"\0" * 6))
    smooth = np.broadcast_to(np.linspace(0, 255, 32, dtype=np.uint8)[None, :, None], (32, 32, 3)).copy()
    back = compressed_image_to_rgb(compressed_image_msg(smooth, quality=95))
    assert back.shape == smooth.shape and np.abs(back.astype(int) - smooth).mean() < 3.0
    with pytest.raises(ConversionError):
        image_msg(np.zeros((4, 4), np.uint8))
