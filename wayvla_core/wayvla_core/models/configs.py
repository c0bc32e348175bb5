"""Model configurations: ``tiny`` (unit tests), ``small`` (trainable on 2 CPU cores, the bundled default),
``small_conv`` (``small`` with a convolutional front end at 96 px: the multi-task recipe's), ``tiny_conv`` (its
test stand-in) and ``pi05`` (PaliGemma 3B = SigLIP So400m/14 + Gemma-2B, with the pi0.5 Gemma-300M action
expert)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from wayvla_core.models.gemma import GemmaConfig
from wayvla_core.models.text import TEXT_VOCAB
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import N_RESERVED

OWN_VOCAB = TEXT_VOCAB + N_RESERVED  # byte-level instruction ids + specials, then the 338 waypoint ids


@dataclass(frozen=True)
class VisionConfig:
    """``kind="vit"``: SigLIP-style ViT: patch embedding, learned positions, pre-LN blocks, final LN.
    ``kind="conv"``: ``conv_vision.ConvEncoder``, one stride-2 stage per ``channels`` entry (so ``patch_size`` is
    2 ** stages, ``width`` the last stage's channels; depth / heads / mlp_dim unused). Either: optional average
    pooling of the grid (``pool`` x ``pool``) before the linear projector to the backbone width."""

    image_size: int
    patch_size: int
    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    pool: int = 1
    norm_eps: float = 1e-6
    kind: str = "vit"  # "vit" | "conv"
    channels: tuple[int, ...] = ()  # conv: channels per stage

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(self.channels))  # a list from config.json
        if self.kind not in ("vit", "conv"):
            raise ValueError(f"vision kind must be 'vit' or 'conv', got {self.kind!r}")
        if self.kind == "conv" and (not self.channels or self.patch_size != 2 ** len(self.channels)
                                    or self.width != self.channels[-1]):
            raise ValueError(f"a conv encoder needs channels, patch_size = 2 ** len(channels) and width = "
                             f"channels[-1]; got channels {self.channels}, patch_size {self.patch_size}, "
                             f"width {self.width}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size}")
        if (self.image_size // self.patch_size) % self.pool:
            raise ValueError(f"the {self.grid}x{self.grid} patch grid is not divisible by pool {self.pool}")
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} must be a multiple of num_heads {self.num_heads}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_tokens(self) -> int:
        """Image tokens per camera after pooling."""
        return (self.grid // self.pool) ** 2


@dataclass(frozen=True)
class WayvlaConfig:
    name: str
    profile: str
    vision: VisionConfig
    backbone: GemmaConfig
    expert: GemmaConfig
    image_size: int
    cameras: tuple[str, ...] = ("external", "left_wrist")
    max_text_len: int = 48
    action_horizon: int = 32
    num_denoise_steps: int = 10
    conditioning: str = "ngm"  # "ngm" | "suffix" | "naive"

    def __post_init__(self) -> None:
        get_profile(self.profile)  # raises on an unknown profile
        if self.image_size != self.vision.image_size:
            raise ValueError(f"image_size {self.image_size} disagrees with vision.image_size {self.vision.image_size}")
        if not self.cameras:
            raise ValueError("a config needs at least one camera")
        b, e = self.backbone, self.expert
        if (e.depth, e.num_kv_heads, e.head_dim) != (b.depth, b.num_kv_heads, b.head_dim):
            raise ValueError(
                "the expert attends to the backbone's per-layer K/V, so depth, num_kv_heads and head_dim must match: "
                f"backbone {(b.depth, b.num_kv_heads, b.head_dim)}, expert {(e.depth, e.num_kv_heads, e.head_dim)}"
            )
        if self.conditioning not in ("ngm", "suffix", "naive"):
            raise ValueError(f"conditioning must be 'ngm', 'suffix' or 'naive', got {self.conditioning!r}")

    @property
    def num_image_tokens(self) -> int:
        return self.vision.num_tokens * len(self.cameras)


def _gemma(width, depth, mlp_dim, num_heads, num_kv_heads, head_dim, vocab_size) -> GemmaConfig:
    return GemmaConfig(width, depth, mlp_dim, num_heads, num_kv_heads, head_dim, vocab_size)


_VISION = {
    "tiny": VisionConfig(image_size=28, patch_size=14, width=32, depth=1, num_heads=2, mlp_dim=64),
    "small": VisionConfig(image_size=56, patch_size=14, width=128, depth=2, num_heads=2, mlp_dim=512),
    "pi05": VisionConfig(image_size=224, patch_size=14, width=1152, depth=27, num_heads=16, mlp_dim=4304),
    # 96 px, four stride-2 stages: a 6 x 6 grid of 128-wide tokens a camera (the ViT's 4 x 4 at 56 px cannot
    # show a block's yaw or the shelf's blocks: docs/experiments/multitask.md)
    "small_conv": VisionConfig(image_size=96, patch_size=16, width=128, depth=4, num_heads=1, mlp_dim=0,
                               kind="conv", channels=(16, 32, 64, 128)),
    "tiny_conv": VisionConfig(image_size=32, patch_size=8, width=16, depth=3, num_heads=1, mlp_dim=0,
                              kind="conv", channels=(8, 16, 16)),
    # small's ViT at twice the pixels (a block ~4 px, not 2), its 8 x 8 grid pooled 2 x 2: still 16 tokens a
    # camera, so the backbone's sequence and shapes stay small's
    "small_112": VisionConfig(image_size=112, patch_size=14, width=128, depth=2, num_heads=2, mlp_dim=512, pool=2),
}
_BACKBONE = {
    "tiny": _gemma(64, 2, 128, 2, 1, 32, OWN_VOCAB),
    # GeGLU 1.75x: the prefill + block passes fit ~1 period, and the fp16 checkpoint stays under 8 MiB
    "small": _gemma(256, 4, 448, 4, 1, 64, OWN_VOCAB),
    "pi05": _gemma(2048, 18, 16384, 8, 1, 256, 257152),  # Gemma-2B
}
_BACKBONE |= {"small_conv": _BACKBONE["small"], "tiny_conv": _BACKBONE["tiny"], "small_112": _BACKBONE["small"]}
_EXPERT = {
    "tiny": _gemma(32, 2, 64, 2, 1, 32, OWN_VOCAB),
    "small": _gemma(128, 4, 384, 2, 1, 64, OWN_VOCAB),  # GeGLU 3x: 10 Euler steps inside one 33 ms period
    "pi05": _gemma(1024, 18, 4096, 8, 1, 256, 257152),  # Gemma-300M
}
_EXPERT |= {"small_conv": _EXPERT["small"], "tiny_conv": _EXPERT["tiny"], "small_112": _EXPERT["small"]}
# bytes for ours (the sim tasks say ~65), tokens for pi05
_TEXT_LEN = {"tiny": 16, "small": 72, "pi05": 200, "small_conv": 72, "tiny_conv": 16, "small_112": 72}


def config_names() -> list[str]:
    return sorted(_VISION)


def get_config(name: str, profile: str = "dual_arm") -> WayvlaConfig:
    """``tiny`` | ``small`` | ``pi05`` for a robot profile (``dual_arm`` | ``libero``)."""
    if name not in _VISION:
        raise ValueError(f"unknown model config {name!r}; known configs: {', '.join(config_names())}")
    prof = get_profile(profile)
    cameras = ("external", "left_wrist") if profile == "dual_arm" else tuple(prof.camera_names[:2])
    v = _VISION[name]
    return WayvlaConfig(
        name=name,
        profile=profile,
        vision=v,
        backbone=_BACKBONE[name],
        expert=_EXPERT[name],
        image_size=v.image_size,
        cameras=cameras,
        max_text_len=_TEXT_LEN[name],
    )


def pi05_like(profile: str, vision: VisionConfig, backbone: GemmaConfig, expert: GemmaConfig,
              cameras: tuple[str, ...] | None = None, conditioning: str = "ngm", max_text_len: int = 200
              ) -> WayvlaConfig:
    """The config of a pi0.5 checkpoint's own architecture (``weights.pi05_config`` reads it from the shapes).

    Named ``pi05`` when the architecture is pi0.5's (PaliGemma 3B + Gemma-300M, the ``pi05`` config), else
    ``pi05-reduced`` (e.g. the test fixtures: every non-width dimension of pi0.5 at a reduced width and depth).
    Cameras: pi0.5 reads a base camera and two wrist cameras; the default is the robot profile's cameras, up to
    three (``dual_arm``: external, left_wrist, right_wrist)."""
    prof = get_profile(profile)
    exact = (vision, backbone, expert) == (_VISION["pi05"], _BACKBONE["pi05"], _EXPERT["pi05"])
    cams = tuple(cameras) if cameras else tuple(prof.camera_names[:3])
    return WayvlaConfig(name="pi05" if exact else "pi05-reduced", profile=profile, vision=vision, backbone=backbone,
                        expert=expert, image_size=vision.image_size, cameras=cams, max_text_len=max_text_len,
                        conditioning=conditioning)


def with_cameras(cfg: WayvlaConfig, cameras: tuple[str, ...]) -> WayvlaConfig:
    """The same config fed by other cameras (which cameras feed the model is configuration)."""
    return replace(cfg, cameras=tuple(cameras))
