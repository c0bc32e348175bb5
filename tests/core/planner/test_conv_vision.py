"""The conv front end (``small_conv`` / ``tiny_conv``): shapes, a checkpoint round trip that keeps its kind, the
config's refusals, and that its tokens say where a thing is (the coordinate channels)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from wayvla_core.checkpoint import load_checkpoint, save_checkpoint
from wayvla_core.models.configs import VisionConfig, get_config
from wayvla_core.models.conv_vision import ConvEncoder
from wayvla_core.models.vision import VisionEncoder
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


def test_small_112_sees_twice_the_pixels_through_small_s_token_count_and_backbone() -> None:
    """The probed 112 px ViT pools its 8 x 8 grid to small's 16 tokens a camera: a checkpoint of ``small`` keeps
    every weight but the encoder's under it, and a change in one pooled cell moves that cell's token most."""
    big, small = get_config("small_112"), get_config("small")
    assert (big.image_size, big.vision.grid, big.vision.num_tokens) == (112, 8, small.vision.num_tokens)
    assert (big.backbone, big.expert, big.max_text_len) == (small.backbone, small.expert, small.max_text_len)
    torch.manual_seed(0)
    enc = VisionEncoder(big.vision, big.backbone.width).eval()
    x = torch.rand(1, 3, 112, 112) * 2 - 1
    y = x.clone()
    y[..., :28, :28] = -1.0  # the top-left pooled cell (2 x 2 patches of 14 px)
    with torch.inference_mode():
        a, b = enc(x), enc(y)
    assert a.shape == (1, 16, big.backbone.width)
    moved = (a - b).abs().amax(-1)
    assert moved[0, 0] > 0  # attention mixes the cells, so the others move too, but the changed one most
    assert int(moved[0].argmax()) == 0
