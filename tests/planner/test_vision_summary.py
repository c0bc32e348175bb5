"""The vision encoder's optional summary token: one more token per camera, a position-aware map of the grid."""

from __future__ import annotations

from dataclasses import replace

import torch

from wayvla_core.models.configs import get_config
from wayvla_core.models.vision import VisionEncoder


def test_summary_token_is_appended_starts_at_zero_and_tells_where_a_blob_is() -> None:
    torch.manual_seed(0)
    cfg = replace(get_config("tiny").vision, summary=True)
    enc = VisionEncoder(cfg, 64)
    plain = VisionEncoder(replace(cfg, summary=False), 64)
    plain.load_state_dict({k: v for k, v in enc.state_dict().items() if not k.startswith("summary.")})
    img = torch.full((1, 3, cfg.image_size, cfg.image_size), -1.0)
    out = enc(img)
    assert out.shape == (1, cfg.num_tokens, 64) and cfg.num_tokens == cfg.grid ** 2 + 1
    assert torch.equal(out[:, :-1], plain(img)) and torch.count_nonzero(out[:, -1]) == 0
    torch.nn.init.normal_(enc.summary.weight, std=0.02)
    p = cfg.patch_size
    left, right = img.clone(), img.clone()
    left[..., :p, :p] = 1.0  # the same white patch in two corners of the image
    right[..., -p:, -p:] = 1.0
    a, b = enc(left)[0, -1], enc(right)[0, -1]
    assert (a - b).norm() > 0.5 * a.norm()  # per-position weights: where the patch is changes the token
