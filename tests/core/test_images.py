"""``images.resize_area``: the policy's and the training cache's resize, cv2 INTER_AREA's result whichever way it is
computed (the integral image for frames shrunk by large fractional factors, cv2 elsewhere)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from wayvla_core.images import resize_area


@pytest.mark.parametrize("shape,out", [((480, 640), (56, 56)), ((720, 1280), (96, 96)), ((480, 640), (37, 61)),
                                       ((224, 224), (56, 56)), ((224, 224), (96, 96)), ((40, 48), (56, 56))])
def test_resize_area_gives_cv2_inter_area_pixels(shape: tuple[int, int], out: tuple[int, int]) -> None:
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    smooth = cv2.GaussianBlur(noise, (7, 7), 3)  # a camera's frame is smoother than noise
    ramp = np.broadcast_to(np.linspace(0, 255, shape[1]).astype(np.uint8)[None, :, None], (*shape, 3)).copy()
    for img in (noise, smooth, ramp, noise[..., 0]):
        want = cv2.resize(img, out[::-1], interpolation=cv2.INTER_AREA).astype(int)
        got = resize_area(img, out)
        assert got.shape == want.shape and got.dtype == np.uint8
        diff = np.abs(got.astype(int) - want)
        assert diff.max() <= 1 and (diff > 0).mean() < 1e-2, (diff.max(), (diff > 0).mean())
    flat = np.full((*shape, 3), 200, np.uint8)
    assert (resize_area(flat, out) == 200).all()  # a uniform frame stays uniform, nothing lost at the borders
