"""The conv front end (``small_conv`` / ``tiny_conv``): shapes, a checkpoint round trip that keeps its kind, the
config's refusals, and that its tokens say where a thing is (the coordinate channels)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from wayvla_core.checkpoint import load_checkpoint, save_checkpoint
from wayvla_core.models.configs import VisionConfig, get_config
from wayvla_core.models.conv_vision import ConvEncoder
from wayvla_core.policy import random_init


def test_small_conv_shapes_and_token_count() -> None:
    cfg = get_config("small_conv")
    assert (cfg.vision.kind, cfg.image_size, cfg.vision.grid, cfg.vision.num_tokens) == ("conv", 96, 6, 36)
    enc = ConvEncoder(cfg.vision, cfg.backbone.width)
    out = enc(torch.zeros(3, 3, 96, 96))
    assert out.shape == (3, 36, cfg.backbone.width)
    with pytest.raises(ValueError, match=r"\[B, 3, 96, 96\]"):
        enc(torch.zeros(1, 3, 56, 56))


def test_a_conv_checkpoint_reloads_as_a_conv_model_with_the_same_plan(tmp_path: Path) -> None:
    model = random_init("tiny_conv")
    save_checkpoint(tmp_path / "c", model)
    again = load_checkpoint(tmp_path / "c")
    assert again.cfg == model.cfg and again.cfg.vision.channels == (8, 16, 16)
    x = torch.rand(2, 3, 32, 32) * 2 - 1
    with torch.inference_mode():
        assert torch.equal(model.planner.vision(x), again.planner.vision(x))


def test_conv_config_refuses_inconsistent_fields() -> None:
    with pytest.raises(ValueError, match="patch_size = 2 \\*\\* len"):
        VisionConfig(image_size=64, patch_size=16, width=32, depth=3, num_heads=1, mlp_dim=0, kind="conv",
                     channels=(8, 16, 32))
    with pytest.raises(ValueError, match="vision kind"):
        VisionConfig(image_size=64, patch_size=16, width=32, depth=3, num_heads=1, mlp_dim=0, kind="resnet")


def test_conv_tokens_localize_a_dot_after_a_few_steps() -> None:
    """A white dot on black at random places: a linear read-out of the flattened tokens learns its position in
    200 steps (the coordinate channels give even a random trunk the layout)."""
    torch.manual_seed(0)
    cfg = get_config("tiny_conv").vision
    enc = ConvEncoder(cfg, 16)
    head = torch.nn.Linear(cfg.num_tokens * 16, 2)
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=3e-3)

    def batch(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        xy = torch.randint(2, 30, (n, 2))
        img = -torch.ones(n, 3, 32, 32)
        for i, (x, y) in enumerate(xy.tolist()):
            img[i, :, y - 1:y + 2, x - 1:x + 2] = 1.0
        return img, xy.float() / 32

    for _ in range(200):
        img, xy = batch(32)
        loss = ((head(enc(img).flatten(1)) - xy) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    img, xy = batch(256)
    with torch.no_grad():
        err = ((head(enc(img).flatten(1)) - xy) ** 2).mean().item()
    blind = ((xy - xy.mean(0)) ** 2).mean().item()
    assert err < 0.2 * blind, (err, blind)
