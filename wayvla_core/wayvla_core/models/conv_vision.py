"""A convolutional image encoder: the ``small_conv`` configs' front end (a structural stand-in for SigLIP where
no pre-trained weights exist; the ``pi05`` config keeps SigLIP for real ones).

Robomimic / Diffusion Policy style: a ResNet-like trunk with GroupNorm (batch statistics would differ between
training batches and one-image inference), fed two coordinate channels (CoordConv) so that the pooled features
keep where things are. One stride-2 stage per ``channels`` entry (a strided 3x3 conv, then a 3x3 conv added back
as a residual: one conv fewer than a ResNet block halves the cost at the same receptive field here), so the feature
grid is ``image_size / 2**len(channels)``; each grid cell becomes one token, with a learned position embedding,
then the same linear projector to the backbone width as the ViT. Same interface as ``vision.VisionEncoder``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from wayvla_core.models.configs import VisionConfig


def _norm(ch: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, ch // 4), ch)


class ConvStage(nn.Module):
    """Downsample by 2, then a residual block: [B, cin, H, W] -> [B, cout, H/2, W/2]."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.down = nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False)
        self.norm0 = _norm(cout)
        self.conv = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm1 = _norm(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.gelu(self.norm0(self.down(x)))
        return F.gelu(x + self.norm1(self.conv(x)))


class ConvEncoder(nn.Module):
    """images [B, 3, S, S] in [-1, 1] -> image tokens [B, (S / 2**stages / pool)**2, out_width]."""

    def __init__(self, cfg: VisionConfig, out_width: int):
        super().__init__()
        self.cfg = cfg
        chans = (5, *cfg.channels)  # RGB + (x, y) coordinates
        self.stages = nn.ModuleList(ConvStage(a, b) for a, b in zip(chans, chans[1:], strict=False))
        self.position_embedding = nn.Parameter(torch.zeros(cfg.num_tokens, cfg.width))
        self.norm = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.projector = nn.Linear(cfg.width, out_width)
        nn.init.normal_(self.projector.weight, std=0.02)
        nn.init.zeros_(self.projector.bias)
        nn.init.normal_(self.position_embedding, std=0.02)
        s = torch.linspace(-1.0, 1.0, cfg.image_size)
        yy, xx = torch.meshgrid(s, s, indexing="ij")
        self.register_buffer("coords", torch.stack([xx, yy])[None], persistent=False)  # [1, 2, S, S]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        if images.shape[-3:] != (3, c.image_size, c.image_size):
            raise ValueError(f"images must be [B, 3, {c.image_size}, {c.image_size}], got {tuple(images.shape)}")
        x = torch.cat([images, self.coords.expand(images.shape[0], -1, -1, -1).to(images.dtype)], dim=1)
        for stage in self.stages:
            x = stage(x)
        if c.pool > 1:
            x = F.avg_pool2d(x, c.pool)
        x = x.flatten(2).transpose(1, 2) + self.position_embedding  # [B, tokens, width]
        return self.projector(self.norm(x))


def make_encoder(cfg: VisionConfig, out_width: int) -> nn.Module:
    """The encoder ``cfg.kind`` names: this module's ``ConvEncoder`` or ``vision.VisionEncoder`` (SigLIP)."""
    from wayvla_core.models.vision import VisionEncoder

    return (ConvEncoder if cfg.kind == "conv" else VisionEncoder)(cfg, out_width)
