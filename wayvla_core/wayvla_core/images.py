"""JPEG encoding of RGB frames: the one codec of the demonstration bags, the recorder and the sim (no ROS)."""

from __future__ import annotations

import cv2
import numpy as np


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB array."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an array of shape {rgb.shape}")
    return buf.tobytes()


def decode_jpeg(data: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB from JPEG (or PNG) bytes."""
    bgr = cv2.imdecode(np.frombuffer(bytes(data), dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("compressed image data could not be decoded (not a JPEG/PNG?)")
    return np.ascontiguousarray(bgr[..., ::-1])


def _edges(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """The n_out + 1 cell edges of an n_in -> n_out area resize, as (pixel index, fraction into that pixel)."""
    x = np.arange(n_out + 1) * (n_in / n_out)
    i = np.minimum(np.floor(x).astype(np.intp), n_in - 1)
    return i, x - i


def resize_area(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """An (H, W, C) uint8 image area-averaged to ``hw`` (cv2 INTER_AREA's result). A camera frame shrunk by a large
    fractional factor (640 x 480 -> 56 x 56: cv2 1.1 ms, here 0.65) goes through the integral image instead: each
    output pixel is the four-corner difference of the integral over its cell, sampled at the fractional edges by
    bilinear interpolation, which is exact (the integral of a piecewise-constant image is bilinear inside each
    pixel); the result differs from cv2's by one level on a few pixels in ten thousand (rounding). Whole-number
    factors, mild ones and enlargements go to cv2 (its faster paths there)."""
    h, w = image.shape[:2]
    oh, ow = hw
    if (h % oh == 0 and w % ow == 0) or h < 4 * oh or w < 4 * ow:
        return cv2.resize(image, (ow, oh), interpolation=cv2.INTER_AREA)
    f = cv2.integral(image)  # [H + 1, W + 1, C] int32: the sums of image[:y, :x]
    f = f if f.ndim == 3 else f[..., None]
    yi, fy = _edges(h, oh)
    xi, fx = _edges(w, ow)
    a = f[yi]
    rows = a + (f[yi + 1] - a) * fy[:, None, None]  # the integral at the cells' row edges [oh + 1, W + 1, C]
    a = rows[:, xi]
    g = a + (rows[:, xi + 1] - a) * fx[None, :, None]  # ... and at their column edges [oh + 1, ow + 1, C]
    sums = g[1:, 1:] - g[:-1, 1:] - g[1:, :-1] + g[:-1, :-1]
    out = np.rint(sums * (oh * ow / (h * w))).clip(0, 255).astype(np.uint8)
    return out if image.ndim == 3 else out[..., 0]
