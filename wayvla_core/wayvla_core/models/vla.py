"""The coupled model (paper §4, Fig. 2): planner backbone + action expert sharing the prefix K/V, and its joint loss.

loss = CE(planner windows) + λ·FM(expert segments), λ = 1.7, both into the backbone. The expert reads the backbone's
prefix K/V of the segment's own observation; with knowledge insulation that K/V is detached, so the expert's
gradients stop at the backbone (the paper keeps the path, weighted by λ).

The model knows nothing of ROS. It carries what turns robot units into its inputs: the action-vector NormStats
(``normalizer``) and σ_Δ (a buffer of the expert), so a checkpoint of this one object is a complete policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields

import numpy as np
import torch
from torch import nn

from wayvla_core.models.configs import WayvlaConfig
from wayvla_core.models.expert import ActionExpert
from wayvla_core.models.planner import PlannerModel, PrefixCache, PrefixInputs
from wayvla_core.models.vision import preprocess_image
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import NormStats, WaypointTokenizer

FM_WEIGHT = 1.7


class Normalizer:
    """NormStats of the action vector as torch ops (same formula: [q01, q99] -> [-1, 1], clipped)."""

    def __init__(self, stats: NormStats):
        self.stats = stats
        self.lo = torch.as_tensor(stats.q01, dtype=torch.float32)
        self.scale = torch.as_tensor(stats.scale, dtype=torch.float32)

    def normalize(self, x: torch.Tensor, dims: slice = slice(None)) -> torch.Tensor:
        lo, sc = self.lo[dims].to(x), self.scale[dims].to(x)
        return ((x - lo) / sc - 1.0).clamp(-1.0, 1.0)

    def unnormalize(self, y: torch.Tensor, dims: slice = slice(None)) -> torch.Tensor:
        return (y + 1.0) * self.scale[dims].to(y) + self.lo[dims].to(y)


def default_norm_stats(profile_name: str) -> NormStats:
    """Before any data: the robot's position limits span [-1, 1] (libero, with no description: [-1, 1] itself)."""
    p = get_profile(profile_name)
    try:
        lim = p.limits()
        return NormStats(lim.position_lo, lim.position_hi)
    except (ValueError, RuntimeError):
        return NormStats(-np.ones(p.action_dim), np.ones(p.action_dim))


class ObjectHeads(nn.Module):
    """The training-only localization read-outs: target objects' [x, y, cos n*yaw, sin n*yaw] (K x 4) from a plan
    position's hidden state (``plan``) and from one camera's image tokens flattened, a weight per token position
    (``vision``)."""

    def __init__(self, width: int, image_tokens: int, n_objects: int):
        super().__init__()
        self.plan = nn.Linear(width, 4 * n_objects)
        self.vision = nn.Linear(image_tokens * width, 4 * n_objects)


class WayvlaModel(nn.Module):
    def __init__(
        self,
        cfg: WayvlaConfig,
        norm_stats: NormStats | None = None,
        sigma_delta: np.ndarray | None = None,
        text_tokenizer=None,
        fm_weight: float = FM_WEIGHT,
        knowledge_insulation: bool = False,
    ):
        super().__init__()
        self.cfg = cfg
        self.profile = p = get_profile(cfg.profile)
        norm_stats = norm_stats if norm_stats is not None else default_norm_stats(cfg.profile)
        if norm_stats.dim != p.action_dim:
            raise ValueError(
                f"normalization statistics have {norm_stats.dim} dims; profile {p.name!r} needs the action vector "
                f"({p.action_dim}: {p.n_config} config + {p.n_gripper} grippers)"
            )
        self.normalizer = Normalizer(norm_stats)
        tok = WaypointTokenizer(p, norm_stats, vocab_size=cfg.backbone.vocab_size)
        self.planner = PlannerModel(cfg, tok, text_tokenizer)
        self.expert = ActionExpert(cfg.expert, p.n_config, p.n_gripper, cfg.action_horizon, cfg.conditioning)
        self.fm_weight, self.knowledge_insulation = fm_weight, knowledge_insulation
        self.object_head: ObjectHeads | None = None  # training only (add_object_head); never saved
        self.object_weight = self.object_vision_weight = 0.0
        self.object_first_block = False
        self.object_yaw_weight = 0.0
        if sigma_delta is not None:
            self.set_sigma_delta(sigma_delta)

    @property
    def norm_stats(self) -> NormStats:
        return self.normalizer.stats

    @property
    def sigma_delta(self) -> np.ndarray:
        return self.expert.sigma_delta.detach().cpu().numpy().astype(np.float64)

    def set_sigma_delta(self, sigma: np.ndarray) -> None:
        s = torch.as_tensor(np.asarray(sigma, dtype=np.float32).reshape(-1))
        if s.shape[0] != self.profile.n_config or not torch.all(torch.isfinite(s) & (s > 0)):
            raise ValueError(f"sigma_delta must be {self.profile.n_config} finite positive values, got {s.tolist()}")
        self.expert.sigma_delta.copy_(s)

    @property
    def device(self) -> torch.device:
        return self.expert.action_out.weight.device

    # --- batches (collated DemoDataset dicts, robot units) -> model inputs ---------------------------------
    def image_tensor(self, imgs: torch.Tensor) -> torch.Tensor:
        """uint8 [N, H, W, 3] -> the vision encoder's input [N, 3, S, S] in [-1, 1] on the model's device."""
        size = self.cfg.image_size
        if tuple(imgs.shape[1:3]) == (size, size):
            return imgs.to(self.device).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        return torch.stack([preprocess_image(c.cpu().numpy(), size) for c in imgs]).to(self.device)

    def prefix_inputs(self, batch: dict) -> PrefixInputs:
        """images [B, n_cam, H, W, 3] uint8 in the config's camera order, instruction list, state_ids [B, L]."""
        dev = self.device
        imgs = batch["images"]
        if imgs.shape[1] != len(self.cfg.cameras):
            raise ValueError(f"batch has {imgs.shape[1]} cameras; the model is fed by {list(self.cfg.cameras)}")
        x = self.image_tensor(imgs.flatten(0, 1)).unflatten(0, imgs.shape[:2])
        text = [self.planner.text_tokenizer.encode(t) for t in batch["instruction"]]
        return PrefixInputs(
            images=x,
            image_pad=torch.zeros(x.shape[:2], dtype=torch.bool, device=dev),
            text_ids=torch.as_tensor(np.stack([t[0] for t in text]), device=dev).long(),
            text_pad=torch.as_tensor(np.stack([t[1] for t in text]), device=dev).bool(),
            state_ids=batch["state_ids"].to(dev).long(),
        )

    def planner_loss(self, batch: dict, decoder: str = "block_ar") -> torch.Tensor:
        return self.planner_terms(batch, decoder)[0]

    def planner_terms(self, batch: dict, decoder: str = "block_ar", self_feed_prob: float = 0.0
                      ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, dict[str, torch.Tensor]]:
        """(plan cross-entropy, the two auxiliary object losses (plan positions, image tokens) or None when there
        is no object head, their unweighted yaw errors). ``self_feed_prob`` (training only): share of windows fed
        the planner's own blocks (``self_fed_inputs``)."""
        L = self.profile.block_len
        ids, mask = batch["target_ids"].to(self.device), batch["target_mask"].to(self.device)
        n_max = int(mask.sum(1).max())
        ids = ids[:, :n_max].reshape(ids.shape[0], -1)
        pad = (~mask[:, :n_max])[:, :, None].expand(-1, -1, L).reshape(ids.shape[0], -1)
        inp = batch.get("input_ids")
        if inp is not None:
            inp = inp.to(self.device)[:, :n_max].reshape(ids.shape[0], -1)
        x = self.prefix_inputs(batch)
        if self_feed_prob and self.training:
            inp = self.self_fed_inputs(x, ids if inp is None else inp, n_max, decoder, self_feed_prob)
        if self.object_head is None or "objects" not in batch:
            return self.planner.loss(x, ids, pad, decoder, input_ids=inp), None, None, {}
        ce, h, hpad = self.planner.loss(x, ids, pad, decoder, input_ids=inp, return_hidden=True)
        if self.object_first_block:  # positions that see the prefix only: no teacher-forced waypoint to copy
            h, hpad = h[:, :L], hpad[:, :L]
        obj, metrics = self.object_loss(h, hpad, batch)
        if not self.object_vision_weight:  # no second ViT pass for a read-out that does not count
            return ce, obj, None, metrics
        tokens = self.planner.vision(x.images[:, 0])  # [B, N, W]: the first camera's (the external one)
        obj_vision, m = self.object_loss(tokens.flatten(1)[:, None], None, batch, self.object_head.vision,
                                         name="obj_vision")
        return ce, obj, obj_vision, metrics | m

    def self_fed_inputs(self, x: PrefixInputs, inp: torch.Tensor, n_blocks: int, decoder: str,
                        prob: float) -> torch.Tensor:
        """Scheduled sampling (training only): with probability ``prob`` a window's teacher-forced blocks become
        the planner's own greedy decoding (with ``decoder``) of the same prefix, the targets staying the
        demonstration's. At run time block k follows the planner's block k - 1; teacher-forced, block k could read
        where the motion goes off the demonstration's block k - 1 instead of off the images. inp [B, K*L]."""
        rows = (torch.rand(inp.shape[0]) < prob).to(inp.device)
        if not bool(rows.any()):
            return inp
        chosen = PrefixInputs(**{f.name: getattr(x, f.name)[rows] for f in fields(x)})  # decode only those
        out = inp.clone()
        out[rows] = self.planner.decode(chosen, decoder, max_blocks=n_blocks, allow_end=False).raw_ids  # no grad
        return out

    def add_object_head(self, n_objects: int, weight: float, vision_weight: float = 0.0,
                        first_block: bool = False, yaw_weight: float = 0.0) -> None:
        """Auxiliary localization (training only, never saved): the target objects' xy from every plan position's
        hidden state (weight ``weight``) and from the first camera's image tokens (``vision_weight``). Exact
        previous waypoints and the arm's own state let the planner continue a demonstration without looking at
        the scene; the first loss asks the positions that decode the plan to carry the scene, the second makes
        the vision encoder bring the objects out of its tokens, where the plan's loss alone reaches it ~1,000
        times weaker than the backbone (the objects are a few pixels; see the README's results). With
        ``first_block`` the plan read-out is on the first block's positions only, which see the prefix and no
        teacher-forced waypoint. ``yaw_weight`` adds the yaws that decide a grasp (the banana's, the blocks'), as
        (cos n*yaw, sin n*yaw), to both read-outs: a plan that puts the gripper at the object closed across it
        still fails."""
        self.object_head = ObjectHeads(self.cfg.backbone.width, self.cfg.vision.num_tokens, n_objects).to(self.device)
        self.object_weight, self.object_vision_weight = float(weight), float(vision_weight)
        self.object_yaw_weight = float(yaw_weight)
        self.object_first_block = bool(first_block)

    def object_loss(self, h: torch.Tensor, hpad: torch.Tensor | None, batch: dict, head: nn.Linear | None = None,
                    name: str = "obj") -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(loss, metrics): the MSE of the positions in decimetres over the valid objects of the windows that have
        them, at every unpadded position of h [B, T, D] (read out by ``head``, default the plan positions' one),
        plus ``object_yaw_weight`` x the squared error of (cos n*yaw, sin n*yaw) over the objects whose yaw counts
        (unweighted in the metrics, ``name + "_yaw"``: 0 = exact, ~1 = a read-out blind to the yaw)."""
        labels = batch["objects"].to(self.device).float()  # [B, K, 4]: x, y (m), cos, sin
        valid = batch["objects_valid"].to(self.device)  # [B, K, 2]: position, yaw
        pred = (head if head is not None else self.object_head.plan)(h).view(*h.shape[:2], -1, 4)  # [B, T, K, 4]
        keep = torch.ones(h.shape[:2], dtype=torch.bool, device=h.device) if hpad is None else ~hpad
        loss, metrics = h.sum() * 0.0, {}
        w = keep[:, :, None] & valid[:, None, :, 0]  # [B, T, K]
        if bool(w.any()):
            loss = loss + ((pred[..., :2] - 10.0 * labels[:, None, :, :2]) ** 2).sum(-1)[w].mean()
        w = keep[:, :, None] & valid[:, None, :, 1]
        if self.object_yaw_weight and bool(w.any()):
            yaw = ((pred[..., 2:] - labels[:, None, :, 2:]) ** 2).sum(-1)[w].mean()
            loss = loss + self.object_yaw_weight * yaw
            metrics[f"{name}_yaw"] = yaw.detach()
        return loss, metrics

    def object_frames_loss(self, frames: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The image-token read-out on extra labelled frames ({"images": uint8 [B, H, W, 3] of the first camera,
        "objects", "objects_valid"}): a yaw is a few pixels, and the few pre-grasp windows of a planner batch
        leave it unlearned; these frames cost one small ViT pass each (training only). -> (loss, metrics)."""
        tokens = self.planner.vision(self.image_tensor(frames["images"]))  # [B, N, W]
        return self.object_loss(tokens.flatten(1)[:, None], None, frames, self.object_head.vision, name="obj_frames")

    def expert_inputs(self, batch: dict) -> dict[str, torch.Tensor]:
        """Robot units -> the expert's normalized state, goal, gripper command and duration."""
        dev, n = self.device, self.profile.n_config
        return {
            "state": self.normalizer.normalize(batch["state"].to(dev).float()),
            "q": self.normalizer.normalize(batch["waypoint_q"].to(dev).float(), slice(0, n)),
            "closed": (batch["waypoint_gripper"].to(dev) > 0.5).long(),
            "duration": batch["duration"].to(dev).long(),
        }

    def prefix(self, x: PrefixInputs) -> PrefixCache:
        """The backbone's prefix K/V for the expert (detached under knowledge insulation)."""
        cache = self.planner.prefill(x)
        if self.knowledge_insulation:
            cache.kv = [(k.detach(), v.detach()) for k, v in cache.kv]
        return cache

    def expert_loss(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        cache = self.prefix(self.prefix_inputs(batch))
        e = self.expert_inputs(batch)
        actions = self.normalizer.normalize(batch["actions"].to(self.device).float())
        valid = batch["action_mask"].to(self.device)
        return self.expert.fm_loss(cache.kv, cache.pad, actions, valid, e["state"], e["q"], e["closed"],
                                   e["duration"], generator)

    def forward(self, planner_batch: dict | None, expert_batch: dict | None, decoder: str = "block_ar",
                self_feed_prob: float = 0.0) -> dict[str, torch.Tensor]:
        """{'loss': the joint loss, and its parts detached: 'ce', 'fm', with an object head 'obj', 'obj_vision',
        'obj_frames' and their yaw errors}; a missing batch contributes 0. ``self_feed_prob``: see
        ``self_fed_inputs``."""
        zero = torch.zeros((), device=self.device)
        ce, obj, obj_vision, metrics = (self.planner_terms(planner_batch, decoder, self_feed_prob)
                                        if planner_batch is not None else (zero, None, None, {}))
        obj = zero if obj is None else obj
        obj_vision = zero if obj_vision is None else obj_vision
        fm = self.expert_loss(expert_batch) if expert_batch is not None else zero
        loss = ce + self.fm_weight * fm + self.object_weight * obj + self.object_vision_weight * obj_vision
        frames = planner_batch.get("object_frames") if planner_batch is not None else None
        if frames is not None and self.object_head is not None:
            obj_frames, m = self.object_frames_loss(frames)
            loss = loss + self.object_vision_weight * obj_frames
            metrics = metrics | m
        out = {"loss": loss, "ce": ce.detach(), "fm": fm.detach()}
        if self.object_head is not None:
            out["obj"] = obj.detach()
            if self.object_vision_weight:
                out["obj_vision"] = obj_vision.detach()
            if frames is not None:
                out["obj_frames"] = obj_frames.detach()
            out.update(metrics)  # the yaw errors, when there are yaws to read
        return out

    # --- inference -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_actions(
        self,
        cache: PrefixCache,
        state: torch.Tensor,
        q: torch.Tensor,
        closed: torch.Tensor,
        duration: torch.Tensor,
        noise: torch.Tensor | None = None,
        steps: int | None = None,
    ) -> torch.Tensor:
        """Robot-unit inputs ([B, A], [B, n], [B, n_g] bool, [B]) -> [B, D, A] robot-unit actions, reusing cache."""
        n = self.profile.n_config
        out = self.expert.sample(
            cache.kv, cache.pad, self.normalizer.normalize(state.float()),
            self.normalizer.normalize(q.float(), slice(0, n)), closed.long(), duration.long(), noise,
            steps or self.cfg.num_denoise_steps,
        )
        return self.normalizer.unnormalize(out)


def trainable_share(model: nn.Module) -> tuple[int, int]:
    """(trainable, total) parameter counts."""
    params: Sequence[nn.Parameter] = list(model.parameters())
    return sum(p.numel() for p in params if p.requires_grad), sum(p.numel() for p in params)
