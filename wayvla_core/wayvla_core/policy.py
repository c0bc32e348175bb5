"""The policy objects a node calls (openpi style: the model knows nothing of ROS).

    planner = Planner.from_checkpoint("ckpt/")           # or Planner(model) / Planner(random_init("tiny"))
    plan = planner.plan(observation)                      # -> wayvla_core.types.Plan (robot units)
    executor = Executor.sharing(planner)                  # co-located: one model, one copy of the weights
    actions = executor.actions(observation, None, state, plan.waypoints[0], prefix=planner.last_prefix)

Both own normalization, tokenization, image resizing/normalization (nodes pass camera images as they arrive,
(H, W, 3) uint8 RGB), device placement and inference mode. ``Executor.actions`` computes the prefix K/V once per
segment and runs every denoising step over it; ``prefix=planner.last_prefix`` reuses the planner's own prefill for
the first segment of a plan (same observation, same state), so that segment costs no extra backbone pass.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from wayvla_core.checkpoint import load_checkpoint
from wayvla_core.images import resize_area
from wayvla_core.models.compiled import status_line
from wayvla_core.models.configs import get_config
from wayvla_core.models.planner import DECODERS, PrefixCache
from wayvla_core.models.vla import WayvlaModel
from wayvla_core.types import Observation, Plan, Waypoint


@dataclass
class CachedPrefix:
    """A prefilled prefix and what it was computed from (so a reuse can be checked)."""

    cache: PrefixCache
    stamp_s: float
    state: np.ndarray
    instruction: str


def random_init(config_name: str = "tiny", profile: str = "dual_arm", conditioning: str | None = None,
                seed: int = 0) -> WayvlaModel:
    """A randomly initialized model (no data needed): NormStats from the robot's position limits, σ_Δ = 1.

    Nodes use it before a trained checkpoint exists; it plans syntactically valid but meaningless plans.
    """
    cfg = get_config(config_name, profile)
    if conditioning is not None:
        cfg = replace(cfg, conditioning=conditioning)
    with torch.random.fork_rng(devices=[]):  # the caller's global RNG stream is left as it was
        torch.manual_seed(seed)
        return WayvlaModel(cfg).eval()


class _PolicyBase:
    def __init__(self, model: WayvlaModel, device: str | torch.device = "cpu", lock: threading.Lock | None = None):
        if not isinstance(model, WayvlaModel):
            raise TypeError(f"expected a WayvlaModel, got {type(model).__name__}; load one with from_checkpoint")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.profile = model.profile
        self.lock = lock or threading.Lock()  # one model may serve two threads (co-located planner + executor)

    def _observation(self, observation: Observation, instruction: str | None,
                     state: np.ndarray | None = None) -> Observation:
        if not isinstance(observation, Observation):
            raise TypeError(f"expected a wayvla_core.types.Observation, got {type(observation).__name__}")
        text = instruction if instruction is not None else observation.instruction
        if not isinstance(text, str) or not text.strip():
            raise ValueError("an instruction is needed: pass one or set observation.instruction")
        s = np.asarray(observation.state if state is None else state, dtype=np.float64).reshape(-1)
        if s.shape[0] != self.profile.action_dim:
            raise ValueError(f"state has {s.shape[0]} entries; profile {self.profile.name!r} needs "
                             f"{self.profile.action_dim} ({', '.join(self.profile.joint_names)})")
        if not np.all(np.isfinite(s)):
            raise ValueError("state must be finite")
        closed = observation.gripper_closed
        if closed is not None:
            closed = np.asarray(closed).reshape(-1)
            if closed.shape[0] != self.profile.n_gripper or closed.dtype.kind not in "bui":
                raise ValueError(f"gripper_closed must hold {self.profile.n_gripper} booleans (the commanded "
                                 f"gripper state), got {closed!r}")
            closed = closed.astype(bool)
        return Observation(images=self._images(observation.images), state=s, instruction=text,
                           stamp_s=observation.stamp_s, gripper_closed=closed)

    def _images(self, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The model's cameras, resized to its input size the way the training cache was built (``resize_area``,
        cv2 INTER_AREA's result on uint8, as ``data.dataset.decode_resize``): the same pixels as in training."""
        size, out = self.model.cfg.image_size, {}
        for cam in self.model.cfg.cameras:
            if cam not in images:
                raise ValueError(f"observation lacks camera {cam!r}; this model is fed by "
                                 f"{list(self.model.cfg.cameras)} (got {sorted(images)})")
            img = np.asarray(images[cam])
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ValueError(f"camera {cam!r}: expected an (H, W, 3) uint8 RGB image, got {img.shape} {img.dtype}")
            if img.shape[:2] != (size, size):
                img = resize_area(img, (size, size))
            out[cam] = img
        return out

    def prefix(self, observation: Observation, instruction: str | None = None,
               state: np.ndarray | None = None) -> CachedPrefix:
        """One prefill over images + instruction + state: the K/V every denoising step (and decoding) reads."""
        obs = self._observation(observation, instruction, state)
        with self.lock, torch.inference_mode():
            cache = self.model.planner.prefill_fast(_to(self.model.planner.prepare([obs]), self.device))
        return CachedPrefix(cache, obs.stamp_s, obs.state.copy(), obs.instruction)


def _to(x, device: torch.device):
    """PrefixInputs on ``device``."""
    return type(x)(**{k: getattr(x, k).to(device) for k in x.__dataclass_fields__})


class Planner(_PolicyBase):
    """Observation + instruction -> Plan, with Block-AR (default) or Token-AR decoding."""

    def __init__(self, model: WayvlaModel, device: str | torch.device = "cpu", decoder: str = "block_ar",
                 temperature: float = 0.0, lock: threading.Lock | None = None, seed: int | None = None,
                 value_bins: str = "mode"):
        super().__init__(model, device, lock)
        self.decoder = self._check(decoder)
        self.temperature = temperature
        self.value_bins = value_bins  # VALUE_BINS: a greedy value slot's mode or median bin
        self.generator = torch.Generator(device=self.device)  # the sampled bins at temperature > 0
        if seed is not None:
            self.generator.manual_seed(seed)
        else:
            self.generator.seed()
        self.last_prefix: CachedPrefix | None = None

    @staticmethod
    def _check(decoder: str) -> str:
        if decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {decoder!r}")
        return decoder

    @classmethod
    def from_checkpoint(cls, path: Path | str, device: str | torch.device = "cpu", **kw) -> Planner:
        return cls(load_checkpoint(path, device), device, **kw)

    def compile(self, mode: str = "onnx") -> None:
        """The decode passes after the prefill through ONNX Runtime (``PlannerModel.compile_passes``: ``"onnx"``
        or ``"eager"``), Token-AR's and Block-AR's alike: each pass length exports on its first pass (seconds) and
        is checked against eager, which runs where it cannot. ``compile_status`` says which runs."""
        self.model.planner.compile_passes(mode)

    @property
    def compile_status(self) -> str:
        return self.model.planner.compile_status

    def plan(self, observation: Observation, instruction: str | None = None, decoder: str | None = None) -> Plan:
        """Decode a plan for ``observation`` (robot units; waypoint q in the profile's config order)."""
        decoder = self._check(decoder or self.decoder)
        obs = self._observation(observation, instruction)
        pm = self.model.planner
        with self.lock, torch.inference_mode():
            x = _to(pm.prepare([obs]), self.device)
            res = pm.decode(x, decoder, temperature=self.temperature, generator=self.generator,
                            value_bins=self.value_bins)
        if res.prefix is not None:  # the plan's own prefill, kept for the executor's first segment
            self.last_prefix = CachedPrefix(res.prefix, obs.stamp_s, obs.state.copy(), obs.instruction)
        return res.plans[0]


def pull_to_waypoint(actions: np.ndarray, q: np.ndarray, d: int, pull: float) -> np.ndarray:
    """The expert's joint actions moved by ``pull`` x its endpoint error (q - a_d), ramped in over the d steps
    (0 at the start, the full shift from step d on): pull 1 ends the segment at q exactly, keeping the expert's
    path shape; 0 leaves the actions as they are. Grippers untouched."""
    if not 0.0 <= pull <= 1.0:
        raise ValueError(f"waypoint pull must be in [0, 1], got {pull}")
    n = q.shape[0]
    ramp = np.minimum(1.0, np.arange(1, actions.shape[0] + 1) / d)[:, None]  # [D, 1]
    out = actions.copy()
    out[:, :n] += pull * ramp * (q - actions[d - 1, :n])
    return out


class Executor(_PolicyBase):
    """(observation, instruction, s_i, w_i) -> the expert's D actions in robot units."""

    def __init__(self, model: WayvlaModel, device: str | torch.device = "cpu", steps: int | None = None,
                 seed: int | None = None, lock: threading.Lock | None = None, waypoint_pull: float = 0.0,
                 samples: int = 1):
        super().__init__(model, device, lock)
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.steps = steps or model.cfg.num_denoise_steps
        self.waypoint_pull = waypoint_pull  # see pull_to_waypoint
        self.samples = samples  # flow samples averaged per call: the mean chunk has less of the noise's scatter
        self.generator = torch.Generator(device=self.device)
        if seed is not None:
            self.generator.manual_seed(seed)  # reproducible ε
        else:
            self.generator.seed()  # a fresh, non-deterministic seed
        self.last_timing: dict[str, float] = {}

    @classmethod
    def from_checkpoint(cls, path: Path | str, device: str | torch.device = "cpu", **kw) -> Executor:
        return cls(load_checkpoint(path, device), device, **kw)

    @classmethod
    def sharing(cls, planner: Planner, **kw) -> Executor:
        """Co-located mode: the planner's model (same weights in memory, same device, one lock)."""
        return cls(planner.model, planner.device, lock=planner.lock, **kw)

    @property
    def horizon(self) -> int:
        return self.model.cfg.action_horizon

    def compile(self, mode: str = "step") -> None:
        """The expert's Euler steps through ``torch.compile`` or ONNX Runtime (``ActionExpert.compile_denoise``:
        ``"step"``, ``"loop"``, ``"onnx"`` or ``"eager"``): the next call compiles or exports (seconds, once per
        process) and checks it against the eager steps, falling back to eager where it cannot. ``compile_status``
        says which runs. With ``"onnx"`` the prefix (``PlannerModel.compile_prefill``) goes through ONNX Runtime too
        (co-located, the planner's prefill is the same one)."""
        self.model.expert.compile_denoise(mode)
        self.model.planner.compile_prefill("onnx" if mode == "onnx" else "eager")

    @property
    def compile_status(self) -> str:
        c, e, r = self.model.expert.compiled, self.model.planner.compiled_prefill, self.model.expert.compiled_routes
        if c is None and e is None:
            return "eager (not asked to compile)"
        routes = "" if r is None else f"; {status_line(r, 'goal routes')}"
        return f"{'steps eager' if c is None else c.status}; {status_line(e, 'prefix')}{routes}"

    def _waypoint(self, waypoint: Waypoint) -> tuple[np.ndarray, np.ndarray, int]:
        p = self.profile
        q = np.asarray(waypoint.q, dtype=np.float64).reshape(-1)
        g = np.asarray(waypoint.gripper_closed, dtype=bool).reshape(-1)
        if q.shape[0] != p.n_config or g.shape[0] != p.n_gripper:
            raise ValueError(f"waypoint has {q.shape[0]} joints and {g.shape[0]} grippers; profile {p.name!r} "
                             f"needs {p.n_config} and {p.n_gripper}")
        if not np.all(np.isfinite(q)):
            raise ValueError("waypoint q must be finite")
        d = int(waypoint.duration)
        if not 1 <= d <= self.horizon:
            raise ValueError(f"waypoint duration must be in 1..{self.horizon}, got {d}")
        return q, g, d

    def actions(self, observation: Observation, instruction: str | None, state: np.ndarray, waypoint: Waypoint,
                noise: np.ndarray | None = None, prefix: CachedPrefix | None = None) -> np.ndarray:
        """(D, action_dim) actions from the measured ``state`` toward ``waypoint``; execute the first d of them.

        ``noise`` (D, action_dim) fixes the expert's ε (faithfulness metrics); ``prefix`` reuses a prefill of
        the same observation and state (e.g. ``planner.last_prefix`` for a plan's first segment).
        """
        q, g, d = self._waypoint(waypoint)
        t0 = time.perf_counter()
        if prefix is None:
            prefix = self.prefix(observation, instruction, state)
        else:
            s = np.asarray(state, dtype=np.float64).reshape(-1)
            if prefix.state.shape != s.shape or not np.allclose(prefix.state, s):
                raise ValueError("the reused prefix was computed for another state; pass prefix=None to recompute")
        t1 = time.perf_counter()
        shape = (self.horizon, self.profile.action_dim)
        eps = None
        if noise is not None:
            eps = torch.as_tensor(np.asarray(noise, dtype=np.float32), device=self.device)
            if tuple(eps.shape) != shape:
                raise ValueError(f"noise must have shape {shape}, got {tuple(eps.shape)}")
            eps = eps[None]
        dev, n = self.device, 1 if eps is not None else self.samples  # fixed noise: one draw, as given
        if eps is None:
            eps = torch.randn((n, *shape), generator=self.generator, device=dev)
        # n draws in one batched call: the prefix K/V broadcast along the batch, the goal repeated
        cache = prefix.cache if n == 1 else replace(
            prefix.cache, kv=[(k.expand(n, -1, -1, -1), v.expand(n, -1, -1, -1)) for k, v in prefix.cache.kv],
            pad=prefix.cache.pad.expand(n, -1))
        with self.lock, torch.inference_mode():
            out = self.model.sample_actions(
                cache,
                torch.as_tensor(np.asarray(state, dtype=np.float32).reshape(1, -1), device=dev).expand(n, -1),
                torch.as_tensor(q[None], dtype=torch.float32, device=dev).expand(n, -1),
                torch.as_tensor(g[None], device=dev).expand(n, -1),
                torch.tensor([d] * n, device=dev),
                eps,
                self.steps,
            )  # [n, D, A]
        self.last_timing = {"prefix_s": t1 - t0, "denoise_s": time.perf_counter() - t1}
        a = out.mean(0).cpu().numpy().astype(np.float64)  # the mean of the flow samples
        return pull_to_waypoint(a, q, d, self.waypoint_pull) if self.waypoint_pull else a
