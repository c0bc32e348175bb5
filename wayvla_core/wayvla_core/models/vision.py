"""SigLIP-style ViT image encoder and PaliGemma's linear projector to the backbone width.

Patch embedding (a strided conv, with bias), learned position embeddings, pre-LayerNorm blocks with
multi-head attention (biases) and a tanh-GELU MLP, a final LayerNorm (SigLIP ``post_layernorm``), optional
average pooling of the patch grid, then ``multi_modal_projector.linear``. Module names follow the HF
SigLIP/PaliGemma layout so ``weights.py`` maps checkpoints by name. Output tokens are *not* scaled by
sqrt(width) (PaliGemma's convention for image tokens, see ``gemma.py``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from wayvla_core.models.configs import VisionConfig


class SiglipAttention(nn.Module):
    def __init__(self, width: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj, self.k_proj = nn.Linear(width, width), nn.Linear(width, width)
        self.v_proj, self.out_proj = nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, W = x.shape
        h = self.num_heads

        def split(t: torch.Tensor) -> torch.Tensor:
            return t.view(B, T, h, W // h).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x)))
        return self.out_proj(out.transpose(1, 2).reshape(B, T, W))


class SiglipMLP(nn.Module):
    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(width, mlp_dim), nn.Linear(mlp_dim, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipLayer(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.self_attn = SiglipAttention(cfg.width, cfg.num_heads)
        self.layer_norm2 = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.mlp = SiglipMLP(cfg.width, cfg.mlp_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class SiglipEmbeddings(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.patch_embedding = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.position_embedding = nn.Embedding(cfg.grid**2, cfg.width)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.patch_embedding(images).flatten(2).transpose(1, 2)  # [B, grid^2, W]
        return x + self.position_embedding.weight[None]


class SiglipVisionModel(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.embeddings = SiglipEmbeddings(cfg)
        self.encoder = nn.Module()
        self.encoder.layers = nn.ModuleList(SiglipLayer(cfg) for _ in range(cfg.depth))
        self.post_layernorm = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.embeddings(images)
        for layer in self.encoder.layers:
            x = layer(x)
        return self.post_layernorm(x)


class VisionEncoder(nn.Module):
    """images [B, 3, H, W] in [-1, 1] -> image tokens [B, num_tokens, out_width]."""

    def __init__(self, cfg: VisionConfig, out_width: int):
        super().__init__()
        self.cfg = cfg
        self.vision_model = SiglipVisionModel(cfg)
        self.projector = nn.Linear(cfg.width, out_width)  # PaliGemma multi_modal_projector.linear
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.vision_model.embeddings.position_embedding.weight, std=0.02)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        if images.shape[-3:] != (3, c.image_size, c.image_size):
            raise ValueError(f"images must be [B, 3, {c.image_size}, {c.image_size}], got {tuple(images.shape)}")
        x = self.vision_model(images)
        if c.pool > 1:
            g = c.grid
            x = x.transpose(1, 2).reshape(x.shape[0], c.width, g, g)
            x = F.avg_pool2d(x, c.pool).flatten(2).transpose(1, 2)
        return self.projector(x)


def preprocess_image(image: np.ndarray, size: int) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> [3, size, size] float in [-1, 1] (SigLIP normalization), bilinear resize."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"an image must be (H, W, 3) RGB, got shape {a.shape}")
    t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float()[None] / 255.0
    if t.shape[-2:] != (size, size):
        t = F.interpolate(t, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return (t[0] * 2.0 - 1.0).clamp(-1.0, 1.0)
