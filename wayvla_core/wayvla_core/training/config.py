"""A training run as one frozen config: what it trains on, what it starts from, how it trains.

    TrainConfig(data=DataSpec(Path("data/demos"), demos=(Demos("pepper_banana", 512),)),
                init=InitSpec(parent="vision", keep_stats=True), optim=Optimizer(lr=3e-4, warmup=20),
                trainable=Trainable(freeze_vision=True), ...)

Every section is a frozen dataclass that checks its own values; ``TrainConfig.__post_init__`` checks how they
combine (a flag that would change nothing, or contradicts another, is refused with the reason). ``check_paths``
is the part that looks at the disk (the demos, the layout files), run when a run starts, not when a recipe is
written. ``FLAGS`` maps the `wayvla-train` flags onto the fields: ``config_from_flags`` / ``to_flags`` go both ways.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from wayvla_core.models.vla import FM_WEIGHT

DEMO_SEED_START = 100  # training demos' first seed (the tasks' evaluation seeds are 1000+, tuning seeds 9000+)
TRAIN_STATE = "train_state.pt"  # a run's training state beside its checkpoint (weights, read-out heads, Adam)
DETOUR_AT = ("place", "grasp")  # what a rule's detours perturb (wayvla-sim-demos --place-detours, --grasp-detours)


class ConfigError(ValueError):
    """A training config that contradicts itself or names what does not exist."""


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError(msg)


def _prob(v: float) -> bool:
    return 0.0 <= v <= 1.0


# --- data ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Demos:
    """``episodes`` scripted demonstrations of ``task`` on consecutive seeds from ``seed_start``, as
    ``wayvla-sim-demos`` names them (``<task>_<seed:04d>``). With ``detours`` (PROB, LO, HI) their places
    (``detour_at="place"``, ``wayvla-sim-demos --place-detours``) or their approaches to the objects
    (``"grasp"``, ``--grasp-detours``) are perturbed, recorded in a directory of the store of their own."""

    task: str
    episodes: int
    seed_start: int = DEMO_SEED_START
    detours: tuple[float, float, float] | None = None
    detour_at: str = "place"

    def __post_init__(self) -> None:
        _check(bool(self.task) and self.episodes >= 1 and self.seed_start >= 0,
               f"Demos({self.task!r}, {self.episodes}, {self.seed_start}): a task, >= 1 episodes, a seed >= 0")
        if self.detours is not None:
            prob, lo, hi = self.detours
            _check(0 < prob <= 1 and 0 < lo <= hi <= 0.15,
                   f"Demos({self.task!r}) detours {self.detours}: need 0 < PROB <= 1 and 0 < LO <= HI <= 0.15 m")
        _check(self.detour_at in DETOUR_AT, f"Demos({self.task!r}) detour_at {self.detour_at!r}: one of "
                                            f"{', '.join(DETOUR_AT)}")

    @property
    def subdir(self) -> str:
        """Where in the store the demos lie: the store itself, or a directory named by their detours."""
        if self.detours is None:
            return ""
        return ("" if self.detour_at == "place" else f"{self.detour_at}_") + "detours_{:g}_{:g}_{:g}".format(
            *self.detours)

    @property
    def seeds(self) -> range:
        return range(self.seed_start, self.seed_start + self.episodes)

    def names(self) -> list[str]:
        prefix = f"{self.subdir}/" if self.subdir else ""
        return [f"{prefix}{self.task}_{s:04d}" for s in self.seeds]

    def _detours_arg(self) -> str:
        return "{:g}:{:g}:{:g}".format(*self.detours)

    def __str__(self) -> str:  # the --demos argument
        text = f"{self.task}:{self.episodes}:{self.seed_start}"
        if self.detours is None:
            return text
        return f"{text}:{'' if self.detour_at == 'place' else self.detour_at + ':'}{self._detours_arg()}"

    @classmethod
    def parse(cls, text: str) -> Demos:
        """``TASK:N[:SEED_START[:[grasp:]PROB:LO:HI]]`` (the --demos argument; the last three: place detours, or
        approach detours after ``grasp:``)."""
        parts = text.split(":")
        try:
            at = "place"
            if len(parts) == 7 and parts[3] in DETOUR_AT:
                at = parts.pop(3)
            if len(parts) not in (2, 3, 6):
                raise ValueError
            detours = tuple(float(x) for x in parts[3:]) or None
            return cls(parts[0], int(parts[1]), int(parts[2]) if len(parts) >= 3 else DEMO_SEED_START, detours, at)
        except (ValueError, ConfigError):
            raise argparse.ArgumentTypeError(f"{text!r}: TASK:N[:SEED_START[:[grasp:]PROB:LO:HI]], e.g. "
                                             "pepper_banana:512:100, pepper_swap:384:7000:0.5:0.02:0.06 or "
                                             "shelf_placement:384:7000:grasp:0.5:0.02:0.06") from None

    def describe(self) -> str:
        text = f"{self.episodes} {self.task} demos (seeds {self.seed_start}..{self.seeds[-1]})"
        if self.detours is None:
            return text
        prob, lo, hi = self.detours
        what = "places" if self.detour_at == "place" else "approaches"
        return f"{text} with {prob:g} of their {what} detoured by {lo * 100:g}-{hi * 100:g} cm"

    def command(self, out: Path, image_size: int) -> list[str]:
        """The command that records (only the missing of) these demos into the store ``out``."""
        cmd = ["wayvla-sim-demos", "--task", self.task, "--episodes", str(self.episodes), "--seed-start",
               str(self.seed_start), "--out", str(Path(out) / self.subdir), "--image-size", str(image_size),
               "--skip-existing"]
        return cmd if self.detours is None else [*cmd, f"--{self.detour_at}-detours", self._detours_arg()]


@dataclass(frozen=True)
class Takeovers:
    """DAgger's labels on a policy's own states: ``wayvla-sim-demos --takeover`` of stage ``policy``'s fp16 export on
    ``seeds`` consecutive seeds of ``task`` from ``seed_start``, handed over after a number of control steps drawn
    per seed in ``steps``. Only the seeds where the scripted expert finished keep an episode
    (``<task>_<seed:04d>_t<steps:03d>``, the steps known once recorded), so the rule's episodes are read off its own
    directory of the store, complete once its ``DONE`` file is there."""

    task: str
    seeds: int
    seed_start: int
    policy: str
    steps: tuple[int, int] = (15, 60)
    DONE = "takeovers_done.json"

    def __post_init__(self) -> None:
        lo, hi = self.steps
        _check(bool(self.task) and self.seeds >= 1 and self.seed_start >= 0 and bool(self.policy) and 10 <= lo <= hi,
               f"Takeovers({self.task!r}, {self.seeds}, {self.seed_start}, {self.policy!r}, {self.steps}): a task, "
               ">= 1 seeds, a seed >= 0, a policy stage and 10 <= LO <= HI control steps")

    def __str__(self) -> str:  # the --takeovers argument
        return f"{self.task}:{self.seeds}:{self.seed_start}:{self.policy}:{self.steps[0]}:{self.steps[1]}"

    @classmethod
    def parse(cls, text: str) -> Takeovers:
        """``TASK:SEEDS:SEED_START:POLICY_STAGE:LO:HI`` (the --takeovers argument)."""
        parts = text.split(":")
        try:
            if len(parts) != 6:
                raise ValueError
            return cls(parts[0], int(parts[1]), int(parts[2]), parts[3], (int(parts[4]), int(parts[5])))
        except (ValueError, ConfigError):
            raise argparse.ArgumentTypeError(f"{text!r}: TASK:SEEDS:SEED_START:POLICY_STAGE:LO:HI, e.g. "
                                             "pepper_swap:400:6000:visfz_mt2:130:320") from None

    def dir_name(self) -> str:
        lo, hi = self.steps
        return f"takeovers_{self.policy}_{self.task}_{self.seed_start}_{self.seeds}_{lo}-{hi}"

    def names(self, root: Path) -> list[str]:
        """The recorded episodes, relative to ``root``; a ConfigError while the recording is not complete."""
        d = Path(root) / self.dir_name()
        if not (d / self.DONE).is_file():
            raise ConfigError(f"{self.describe()}: not recorded yet in {d} (make policy records them)")
        return sorted(f"{d.name}/{e.name}" for e in d.iterdir() if (e / "metadata.yaml").is_file())

    def describe(self) -> str:
        lo, hi = self.steps
        return (f"{self.task} takeovers of {self.policy}'s export on seeds {self.seed_start}.."
                f"{self.seed_start + self.seeds - 1} (handed over after {lo}-{hi} steps)")

    def command(self, out: Path, export: Path, image_size: int, seed_start: int, seeds: int) -> list[str]:
        """The command that records ``seeds`` of the rule's seeds from ``seed_start`` into ``out``."""
        lo, hi = self.steps
        return ["wayvla-sim-demos", "--task", self.task, "--episodes", str(seeds), "--seed-start", str(seed_start),
                "--out", str(out), "--image-size", str(image_size), "--takeover", str(export),
                "--takeover-steps", str(lo), str(hi)]


@dataclass(frozen=True)
class Layouts:
    """``count`` labelled layouts per task (``wayvla-sim-layouts``: one first-camera frame each) from seed
    ``seed_start`` (outside the demos' and every task's evaluation seeds)."""

    tasks: tuple[str, ...]
    count: int
    seed_start: int = 30000

    def __post_init__(self) -> None:
        _check(bool(self.tasks) and self.count >= 1, f"Layouts({self.tasks}, {self.count}): tasks and a count >= 1")

    def file_name(self, size: int) -> str:
        # the tasks are in the name: two rules of one count, seed and size but other tasks are other files
        return f"layouts_{'-'.join(self.tasks)}_{self.count}_s{self.seed_start}_{size}px.npz"

    def describe(self) -> str:
        return f"{self.count} layouts per task of {', '.join(self.tasks)} (seeds {self.seed_start}..)"

    def command(self, out: Path, image_size: int, size: int) -> list[str]:
        return ["wayvla-sim-layouts", "--task", *self.tasks, "--count", str(self.count), "--seed-start",
                str(self.seed_start), "--image-size", str(image_size), "--size", str(size), "--out", str(out)]


@dataclass(frozen=True)
class PlanLayouts(Layouts):
    """``count`` layouts per task, each the first planner window a demo of that seed starts with
    (``wayvla-sim-layouts --plans``: the model's cameras at the reset, the instruction, the state and the scripted
    expert's plan), from seed ``seed_start``: more first windows than demos, for the choice the first block makes."""

    seed_start: int = 40000

    def file_name(self, size: int, cameras: tuple[str, ...] = ()) -> str:
        return f"plans_{'-'.join(self.tasks)}_{self.count}_s{self.seed_start}_{size}px_{'-'.join(cameras)}.npz"

    def describe(self) -> str:
        return (f"the first plans of {self.count} layouts per task of {', '.join(self.tasks)} "
                f"(seeds {self.seed_start}..)")

    def command(self, out: Path, image_size: int, size: int, cameras: tuple[str, ...] = (),
                workers: int = 1) -> list[str]:
        return [*super().command(out, image_size, size), "--plans", "--cameras", *cameras, "--workers", str(workers)]


@dataclass(frozen=True)
class DataSpec:
    """Which episodes train: those ``demos`` name, picked from the directory ``root`` (without rules: every episode
    bag under it), plus labelled frames for the image read-out (``layouts`` by rule, written under ``root``, and
    ``pool`` files)."""

    root: Path | None = None
    demos: tuple[Demos, ...] = ()
    takeovers: tuple[Takeovers, ...] = ()
    layouts: Layouts | None = None
    pool: tuple[Path, ...] = ()
    plans: tuple[PlanLayouts, ...] = ()  # extra first planner windows by rule, written under ``root``
    plan_pool: tuple[Path, ...] = ()  # and as files (``--reset-plans``)
    image_size: int = 224  # the camera size the demos are recorded at (the model resizes to its own)
    val_episodes: int | None = None  # held-out episodes (None: ~10 %, at least 1)

    def __post_init__(self) -> None:
        names = self.episode_names()
        _check(len(set(names)) == len(names), f"data: rules {self.demos} name some episodes twice")
        # an episode is known by its directory's name (caches, metadata): a detoured demo and a plain one of the
        # same task and seed would be two episodes of one name
        counts = Counter(Path(n).name for n in names)
        twice = sorted(n for n, k in counts.items() if k > 1)
        _check(not twice, f"data: {twice[:3]} are named both as plain and as detoured demos; give the detoured "
                          "rule seeds of their own")
        _check(self.val_episodes is None or self.val_episodes >= 0, "--val-episodes must be >= 0")
        _check(16 <= self.image_size <= 1024, "--image-size must lie in [16, 1024]")

    def episode_names(self) -> list[str]:
        """The episodes the rules name, in the order training reads them (by name); [] without rules."""
        return sorted(n for d in self.demos for n in d.names())

    def episode_dirs(self) -> list[Path] | None:
        """The rules' episode directories under ``root`` (the demos', then the takeovers' read off the disk, in the
        order of their own names), or None (every episode under ``root``)."""
        if not self.demos and not self.takeovers:
            return None
        names = self.episode_names() + [n for t in self.takeovers for n in t.names(self.root)]
        return [self.root / n for n in sorted(names, key=lambda n: (Path(n).name, n))]

    def pool_files(self, size: int) -> tuple[Path, ...]:
        """Every layout file, the rule's (for the model's image ``size``) first."""
        rule = (self.root / self.layouts.file_name(size),) if self.layouts is not None and self.root else ()
        return rule + tuple(self.pool)

    def plan_files(self, size: int, cameras: tuple[str, ...]) -> tuple[Path, ...]:
        """Every reset-plans file, the rules' (for the model's image ``size`` and ``cameras``) first."""
        rules = tuple(self.root / r.file_name(size, cameras) for r in self.plans) if self.root else ()
        return rules + tuple(self.plan_pool)

    def describe(self) -> str:
        """One line: the demos by rule (or the directory) and the layouts."""
        if not self.demos and not self.takeovers:
            text = f"every episode under {self.root}"
        else:
            text = describe_demos(self.demos, self.takeovers)
        if self.layouts is not None:
            text += f" and {self.layouts.describe()}"
        text += "".join(f" and {r.describe()}" for r in self.plans)
        return text + "".join(f" and layouts {p}" for p in self.pool) + "".join(f" and first plans {p}"
                                                                               for p in self.plan_pool)


def describe_demos(demos: tuple[Demos, ...], takeovers: tuple[Takeovers, ...] = ()) -> str:
    """E.g. "512 demos per task of pepper_banana, pepper_swap (seeds 100..611)" where every rule has the same count
    and seeds, else each rule's own description; then the takeover rules'."""
    if len(demos) > 1 and len({(d.episodes, d.seed_start, d.detours) for d in demos}) == 1 and not demos[0].detours:
        d = demos[0]
        text = (f"{d.episodes} demos per task of {', '.join(x.task for x in demos)} "
                f"(seeds {d.seed_start}..{d.seeds[-1]})")
    else:
        text = ", ".join(d.describe() for d in demos)
    return ", ".join(([text] if text else []) + [t.describe() for t in takeovers])


# --- the other sections --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelSpec:
    config: str = "small"
    profile: str = "dual_arm"
    decoder: str = "block_ar"
    conditioning: str | None = None  # None: the config's (ngm)
    cameras: tuple[str, ...] | None = None  # None: the config's
    fm_weight: float = FM_WEIGHT
    text_tokenizer: Path | None = None  # PaliGemma's SentencePiece model file (config pi05)

    def __post_init__(self) -> None:
        from wayvla_core.models.configs import config_names
        from wayvla_core.models.ngm import MODES
        from wayvla_core.models.planner import DECODERS
        from wayvla_core.profiles import get_profile, profile_names

        _check(self.config in config_names(), f"--config {self.config}: one of {', '.join(config_names())}")
        _check(self.profile in profile_names(), f"--profile {self.profile}: one of {', '.join(profile_names())}")
        _check(self.decoder in DECODERS, f"--decoder {self.decoder}: one of {', '.join(DECODERS)}")
        _check(self.conditioning is None or self.conditioning in MODES,
               f"--conditioning {self.conditioning}: one of {', '.join(MODES)}")
        if self.cameras is not None:
            known = get_profile(self.profile).camera_names
            _check(bool(self.cameras) and all(c in known for c in self.cameras)
                   and len(set(self.cameras)) == len(self.cameras),
                   f"--cameras {' '.join(self.cameras)}: each once, of the {self.profile} robot's {', '.join(known)}")
        _check(self.fm_weight >= 0, "--fm-weight must be >= 0")


@dataclass(frozen=True)
class InitSpec:
    """What the weights start from: a recipe stage (``parent``: its run, or with ``from_export`` the fp16 export
    of its run, as the bundle's runs started) or a wayvla checkpoint directory, and / or an openpi / LeRobot pi0.5
    checkpoint directory (``pi05``, its layout detected; the model config is the one its shapes spell, and
    ``pi05_asset`` picks the statistics of an openpi directory holding several robots' — ``DIR#ASSET_ID`` in
    ``pi05`` says the same); ``keep_stats`` keeps the checkpoint's normalization (token bins, action scaling,
    NGM's sigma; a pi0.5 directory's q01 / q99, sigma then from the data) instead of recomputing it from the data.
    ``committed`` (with ``from_export``): that export is the bundled default as committed at this git revision,
    taken from git instead of re-running the parent's chain. A run resolves ``parent`` to ``checkpoint``."""

    checkpoint: Path | None = None
    parent: str | None = None
    from_export: bool = False
    keep_stats: bool = False
    pi05: Path | None = None
    pi05_asset: str | None = None
    encoder_only: bool = False  # take only the vision encoder from the checkpoint (the rest: a fresh init)
    drop_ngm: bool = False  # leave the checkpoint's NGM route out: a suffix variant started from an NGM checkpoint
    committed: str | None = None  # git revision whose bundled default is the parent's fp16 export

    def __post_init__(self) -> None:
        _check(not self.from_export or self.parent is not None, "init: from_export starts from a parent stage's export")
        _check(self.committed is None or (self.from_export and bool(re.fullmatch(r"[0-9a-f]{7,40}", self.committed))),
               "init: committed names the git revision (hex) of a bundled parent export; it needs from_export")
        _check(not self.encoder_only or self.given,
               "--init-encoder-only takes the vision encoder of --init: pass --init CHECKPOINT")
        _check(not self.drop_ngm or (self.given and not self.encoder_only),
               "--init-drop-ngm leaves the NGM route of --init out: pass --init CHECKPOINT (without "
               "--init-encoder-only, which takes no expert anyway)")
        _check(self.pi05_asset is None or (self.pi05 is not None and bool(self.pi05_asset)),
               "--init-pi05-asset picks the statistics of the --init-pi05 directory: pass --init-pi05 DIR")

    def pi05_source(self) -> tuple[Path, str | None] | None:
        """(the pi0.5 directory, its asset id or None); ``DIR#ASSET_ID`` (as the nodes' ``checkpoint:=``) is split
        where DIR#ASSET_ID itself is no directory."""
        if self.pi05 is None:
            return None
        path, asset = Path(self.pi05), self.pi05_asset
        text = str(self.pi05)
        if "#" in text and not path.is_dir():
            head, _, tail = text.rpartition("#")
            _check(bool(tail) and (asset is None or asset == tail),
                   f"--init-pi05 {text}: '#' must be followed by the asset id (and agree with --init-pi05-asset)")
            path, asset = Path(head), tail
        return path, asset

    @property
    def given(self) -> bool:
        """A wayvla checkpoint starts the run (or will, once ``parent`` is resolved)."""
        return self.checkpoint is not None or self.parent is not None


@dataclass(frozen=True)
class Optimizer:
    """AdamW (betas 0.9, 0.95), linear warm-up then cosine decay to ``lr * min_lr_ratio``, gradient clipping."""

    lr: float = 3e-4
    min_lr_ratio: float = 0.1
    warmup: int | None = None  # None: 5 % of the schedule's steps
    weight_decay: float = 0.01
    clip: float = 1.0
    batch_planner: int = 80  # planner windows per step (global)
    batch_expert: int = 80  # expert segments per step (global)

    def __post_init__(self) -> None:
        _check(self.lr > 0 and _prob(self.min_lr_ratio), "--lr must be > 0 and --min-lr-ratio in [0, 1]")
        _check(self.warmup is None or self.warmup >= 0, "--warmup must be >= 0")
        _check(self.weight_decay >= 0 and self.clip > 0, "--weight-decay must be >= 0 and --clip > 0")
        for name in ("batch_planner", "batch_expert"):
            _check(getattr(self, name) >= 1, f"--{name.replace('_', '-')} must be >= 1")


@dataclass(frozen=True)
class Augmentation:
    """What the batches show besides the demonstrations as they are (targets always stay the demonstration's)."""

    shift_prob: float = 0.1  # ±1-step observation shift of planner windows
    state_noise_prob: float = 0.0  # share of planner windows whose state block is perturbed
    state_noise_bins: int = 0
    plan_noise_prob: float = 0.0  # share of teacher-forced plan blocks perturbed as inputs
    plan_noise_bins: int = 0
    first_window_frac: float = 0.0  # share of each planner batch drawn from the episodes' first windows
    self_feed_prob: float = 0.0  # share of windows fed the planner's own greedy blocks (scheduled sampling)

    def __post_init__(self) -> None:
        _check(_prob(self.shift_prob), "--shift-prob must be in [0, 1]")
        _check(_prob(self.state_noise_prob) and self.state_noise_bins >= 0,
               "--state-noise-prob must be in [0, 1] and --state-noise-bins >= 0")
        _check(_prob(self.plan_noise_prob) and self.plan_noise_bins >= 0,
               "--plan-noise-prob must be in [0, 1] and --plan-noise-bins >= 0")
        _check(_prob(self.self_feed_prob), "--self-feed-prob must be in [0, 1]")
        _check(_prob(self.first_window_frac), "--first-window-frac must be in [0, 1]")


OBJECT_ORDERS = ("task", "arm")


@dataclass(frozen=True)
class ReadOuts:
    """The training-only localization read-outs (never saved): the target objects' xy (and grasp yaws) from the
    plan positions (``object_weight``) and from the first camera's image tokens (``object_vision_weight``), the
    latter also on ``object_frames`` extra labelled frames per step."""

    object_weight: float = 0.0
    object_vision_weight: float = 0.0
    object_yaw_weight: float = 0.0
    object_yaw_names: tuple[str, ...] | None = None  # None: every object with a yaw symmetry
    object_first_block: bool = False  # the plan read-out on the first plan block only
    object_frames: int = 0
    # the plan read-out's objects in the task's order ("task": shelf_placement's as the instruction names them) or
    # per arm, the left arm's object first ("arm": objects.json's ``arm_objects``, the scripted expert's choice)
    object_order: str = "task"
    # the heads start as the --init run's (its train_state.pt) instead of new: a new plan head's loss (~7 against
    # ~0.03 trained, x object_weight) leads the gradient of a stage's first steps into the backbone
    heads_from_init: bool = False

    def __post_init__(self) -> None:
        _check(self.object_weight >= 0 and self.object_vision_weight >= 0,
               "--object-weight and --object-vision-weight must be >= 0")
        _check(self.object_yaw_weight >= 0 and (not self.object_yaw_weight or self.any),
               "--object-yaw-weight must be >= 0 and is a part of the localization losses: it needs "
               "--object-weight or --object-vision-weight > 0")
        _check(not self.object_yaw_names or bool(self.object_yaw_weight),
               "--object-yaw-names picks the yaws of --object-yaw-weight: it needs --object-yaw-weight > 0")
        _check(self.object_frames >= 0 and (not self.object_frames or bool(self.object_vision_weight)),
               "--object-frames must be >= 0 and feeds the image-token read-out: it needs --object-vision-weight > 0")
        _check(not self.object_first_block or bool(self.object_weight),
               "--object-first-block moves the plan-position localization loss: it needs --object-weight > 0")
        _check(self.object_order in OBJECT_ORDERS, f"--object-order must be one of {OBJECT_ORDERS}, got "
               f"{self.object_order!r}")
        # the image tokens do not see the instruction: which arm takes which object is not theirs to read
        _check(self.object_order == "task" or (bool(self.object_weight) and not self.object_vision_weight),
               "--object-order arm is for the plan read-out alone (the image tokens do not see the instruction "
               "that decides the arms' objects): it needs --object-weight > 0 and --object-vision-weight 0")

    @property
    def any(self) -> bool:
        return self.object_weight > 0 or self.object_vision_weight > 0


@dataclass(frozen=True)
class Trainable:
    """Which weights train: all (default), the vision encoder alone, all but the vision encoder, LoRA adapters."""

    vision_only: bool = False
    freeze_vision: bool = False
    lora_rank: int | None = None  # None: 16 for the pi05 config, 0 (full training) otherwise
    knowledge_insulation: bool = False  # no expert gradients into the backbone

    def __post_init__(self) -> None:
        _check(self.lora_rank is None or self.lora_rank >= 0, "--lora-rank must be >= 0")
        _check(not (self.vision_only and self.freeze_vision),
               "--freeze-vision keeps the encoder that --vision-only trains: pass one")


@dataclass(frozen=True)
class Schedule:
    steps: int = 2000  # the learning-rate schedule's length
    stop_at: int | None = None  # end this run at this step of the schedule (resumable); None: the whole schedule
    val_every: int = 100
    val_batches: int = 4
    save_every: int = 200

    def __post_init__(self) -> None:
        for name in ("steps", "val_every", "val_batches", "save_every"):
            _check(getattr(self, name) >= 1, f"--{name.replace('_', '-')} must be >= 1")
        _check(self.stop_at is None or 1 <= self.stop_at <= self.steps,
               f"--stop-at {self.stop_at} must be a step of the schedule, 1..--steps ({self.steps})")

    @property
    def end(self) -> int:
        return self.steps if self.stop_at is None else self.stop_at


@dataclass(frozen=True)
class TrainConfig:
    data: DataSpec = field(default_factory=DataSpec)
    out: Path | None = None  # the checkpoint directory to write
    model: ModelSpec = field(default_factory=ModelSpec)
    init: InitSpec = field(default_factory=InitSpec)
    optim: Optimizer = field(default_factory=Optimizer)
    augment: Augmentation = field(default_factory=Augmentation)
    readouts: ReadOuts = field(default_factory=ReadOuts)
    trainable: Trainable = field(default_factory=Trainable)
    schedule: Schedule = field(default_factory=Schedule)
    seed: int = 0
    resume: bool = False  # continue from out/train_state.pt
    fp16: bool = False  # store the checkpoint's weights as float16
    bf16: bool = False  # mixed precision: forward and loss under bfloat16 autocast; weights and Adam stay float32
    device: str = "auto"
    threads: int | None = None  # torch CPU threads per process

    def __post_init__(self) -> None:
        r, t, init = self.readouts, self.trainable, self.init
        _check(not init.keep_stats or init.given or init.pi05 is not None,
               "--init-stats keeps the --init checkpoint's normalization (or the --init-pi05 directory's): pass "
               "--init CHECKPOINT or --init-pi05 DIR")
        _check(init.pi05 is None or self.model.config == "pi05",
               f"--init-pi05 builds the model the checkpoint's shapes spell: pass --config pi05, not "
               f"--config {self.model.config}")
        _check(not t.vision_only or bool(r.object_frames and r.object_vision_weight),
               "--vision-only trains the encoder on --object-frames' frames (the image-token read-out, "
               "--object-vision-weight > 0) and keeps the rest as --init has it (or at its random "
               "initialization): it needs both")
        _check(not t.freeze_vision or bool((init.given or init.pi05 is not None) and not r.object_vision_weight
                                           and not r.object_frames),
               "--freeze-vision keeps --init's encoder (or --init-pi05's; needs one) and contradicts "
               "--object-vision-weight and --object-frames (they train the encoder)")
        _check(not (self.data.layouts or self.data.pool) or bool(r.object_frames),
               "--object-frames-pool is where --object-frames' frames come from: it needs --object-frames > 0")
        _check(not r.heads_from_init or bool(r.any and init.given and not init.encoder_only),
               "--object-heads-from-init starts the read-out heads from the --init run's: it needs --init RUN_DIR "
               "(a training run's directory, not --init-encoder-only) and a read-out (--object-weight or "
               "--object-vision-weight > 0)")
        _check(self.threads is None or self.threads >= 1, "--threads must be >= 1")

    # -- derived ---------------------------------------------------------------------------------------------
    @property
    def lora_rank(self) -> int:
        """The LoRA rank before the model config is known (``training.model.lora_rank`` keys on the built one)."""
        t = self.trainable.lora_rank
        return t if t is not None else (16 if self.model.config == "pi05" else 0)

    @property
    def warmup(self) -> int:
        w = self.optim.warmup
        return w if w is not None else max(1, self.schedule.steps // 20)

    def pool_files(self) -> tuple[Path, ...]:
        from wayvla_core.models.configs import get_config

        if not (self.data.layouts or self.data.pool):
            return ()
        return self.data.pool_files(get_config(self.model.config, self.model.profile).image_size)

    def plan_files(self) -> tuple[Path, ...]:
        """The reset-plans files of the run (rules' names need the model's image size and cameras)."""
        from wayvla_core.models.configs import get_config

        if not (self.data.plans or self.data.plan_pool):
            return ()
        mcfg = get_config(self.model.config, self.model.profile)
        return self.data.plan_files(mcfg.image_size, tuple(self.model.cameras or mcfg.cameras))

    def check_paths(self) -> None:
        """What a run needs on disk (ConfigError naming the command that makes what is missing)."""
        d = self.data
        if d.root is None:
            raise ConfigError("--data is needed: a directory of demonstration episode bags")
        if self.out is None:
            raise ConfigError("--out is needed: the checkpoint directory to write")
        if self.init.checkpoint is None and self.init.parent is not None:
            raise ConfigError(f"init: the parent stage {self.init.parent!r} is not resolved to a checkpoint; run the "
                              f"stage with `wayvla-train {self.init.parent}` first, or pass --init CHECKPOINT")
        if self.init.checkpoint is not None and not Path(self.init.checkpoint).is_dir():
            raise ConfigError(f"--init {self.init.checkpoint} is not a checkpoint directory")
        if self.readouts.heads_from_init and not (Path(self.init.checkpoint) / TRAIN_STATE).is_file():
            raise ConfigError(f"--object-heads-from-init: {self.init.checkpoint} has no {TRAIN_STATE} (an export, "
                              "or a run from before it was kept): the heads are in a training run's state only; "
                              "start from the run's directory, or leave the flag off for new heads")
        src = self.init.pi05_source()
        if src is not None and not src[0].is_dir():
            raise ConfigError(f"--init-pi05 {src[0]} is not a directory (an openpi PyTorch export or a LeRobot pi05 "
                              "policy); check it with `python -m wayvla_core.checkpoint DIR --no-stats`")
        if not d.root.is_dir():
            raise ConfigError(f"--data {d.root} is not a directory of episode bags")
        for rule in d.demos:
            missing = [n for n in rule.names() if not (d.root / n / "metadata.yaml").is_file()]
            if missing:
                raise ConfigError(f"{len(missing)} of the {rule.describe()} are not under {d.root} (first: "
                                  f"{missing[0]}); record them with `{' '.join(rule.command(d.root, d.image_size))}`")
        for f in self.pool_files():
            if not f.is_file():
                raise ConfigError(f"--object-frames-pool {f} does not exist (write it with wayvla-sim-layouts)")
        for f in self.plan_files():
            if not f.is_file():
                raise ConfigError(f"--reset-plans {f} does not exist (write it with wayvla-sim-layouts --plans; "
                                  "make policy writes a stage's)")

    def with_layout_files(self) -> TrainConfig:
        """The same run with its layouts rule as the file it names (what flags can say)."""
        return replace(self, data=replace(self.data, layouts=None, pool=self.pool_files(), plans=(),
                                          plan_pool=self.plan_files()))

    def to_dict(self) -> dict:
        """Plain JSON types (paths as strings), for a checkpoint's metadata. A config without takeover rules,
        detours, reset plans, ``init.drop_ngm`` or the arms' object order is written as before they existed, as
        the committed bundles' metadata records it."""
        d = _plain(dataclasses.asdict(self))
        if not self.data.takeovers:
            del d["data"]["takeovers"]
        for key in ("plans", "plan_pool"):
            if not getattr(self.data, key):
                del d["data"][key]
        if not self.init.drop_ngm:
            del d["init"]["drop_ngm"]
        if self.readouts.object_order == "task":
            del d["readouts"]["object_order"]
        if not self.readouts.heads_from_init:
            del d["readouts"]["heads_from_init"]
        for rule in d["data"]["demos"]:
            if rule["detours"] is None:
                del rule["detours"]
            if rule["detour_at"] == "place":
                del rule["detour_at"]
        return d

    def with_(self, **paths: Any) -> TrainConfig:
        """A copy with dotted fields replaced: ``cfg.with_(**{"schedule.steps": 10, "seed": 1})`` (each section
        rebuilt once, so fields that are checked together change together)."""
        return _replace_paths(self, {tuple(k.split(".")): v for k, v in paths.items()})


def _replace_paths(obj: Any, values: dict[tuple[str, ...], Any]) -> Any:
    if not values:
        return obj
    direct = {k[0]: v for k, v in values.items() if len(k) == 1}
    nested: dict[str, dict] = {}
    for k, v in values.items():
        if len(k) > 1:
            nested.setdefault(k[0], {})[k[1:]] = v
    for name, sub in nested.items():
        direct[name] = _replace_paths(direct.get(name, getattr(obj, name)), sub)
    return replace(obj, **direct)


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return str(v) if isinstance(v, Path) else v


# --- flags ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Flag:
    flag: str  # spelled out (the docs check greps for it)
    path: str  # the TrainConfig field it sets ("optim.lr")
    kind: Any  # int | float | str | Path | bool (a switch) | list[...] (one or more values)
    help: str
    metavar: str | None = None


FLAGS: tuple[Flag, ...] = (
    Flag("--config", "model.config", str, "model config (tiny | small | small_conv | tiny_conv | pi05)"),
    Flag("--profile", "model.profile", str, "robot profile"),
    Flag("--data", "data.root", Path, "directory of demonstration episode bags (with STAGE: where its demos are)"),
    Flag("--demos", "data.demos", list[Demos.parse], "the episodes of --data to train on, by rule (default: all)",
         metavar="TASK:N[:SEED[:PROB:LO:HI]]"),
    Flag("--takeovers", "data.takeovers", list[Takeovers.parse],
         "takeover episodes of --data to train on too, by rule (make policy records them)",
         metavar="TASK:SEEDS:SEED:STAGE:LO:HI"),
    Flag("--out", "out", Path, "checkpoint directory to write (with STAGE: default RUNS/STAGE)"),
    Flag("--decoder", "model.decoder", str, "planner decoder: block_ar | token_ar"),
    Flag("--conditioning", "model.conditioning", str, "ngm | suffix | naive (default: the config's)"),
    Flag("--cameras", "model.cameras", list[str], "cameras that feed the model, in order (default: the config's)",
         metavar="CAMERA"),
    Flag("--steps", "schedule.steps", int, "length of the learning-rate schedule (with STAGE: one segment)"),
    Flag("--stop-at", "schedule.stop_at", int, "end this run at this step of the schedule (resumable)"),
    Flag("--batch-planner", "optim.batch_planner", int, "planner windows per step (global)"),
    Flag("--batch-expert", "optim.batch_expert", int, "expert segments per step (global)"),
    Flag("--lr", "optim.lr", float, "peak learning rate"),
    Flag("--min-lr-ratio", "optim.min_lr_ratio", float, "cosine decay ends at lr * this"),
    Flag("--warmup", "optim.warmup", int, "warm-up steps (default: 5%% of --steps)"),
    Flag("--weight-decay", "optim.weight_decay", float, "AdamW weight decay"),
    Flag("--clip", "optim.clip", float, "gradient-norm clip"),
    Flag("--fm-weight", "model.fm_weight", float, "λ of CE + λ·FM"),
    Flag("--knowledge-insulation", "trainable.knowledge_insulation", bool, "no expert gradients into the backbone"),
    Flag("--lora-rank", "trainable.lora_rank", int, "LoRA rank (default: 16 for pi05, 0 = full training)"),
    Flag("--val-episodes", "data.val_episodes", int, "held-out episodes (default: ~10%%, at least 1)"),
    Flag("--val-every", "schedule.val_every", int, "validate every this many steps"),
    Flag("--val-batches", "schedule.val_batches", int, "validation batches of each kind"),
    Flag("--save-every", "schedule.save_every", int, "save every this many steps"),
    Flag("--init", "init.checkpoint", Path, "start from this wayvla checkpoint's weights"),
    Flag("--init-encoder-only", "init.encoder_only", bool,
         "take only the vision encoder from --init (e.g. another conditioning mode's); the rest starts fresh"),
    Flag("--init-drop-ngm", "init.drop_ngm", bool,
         "leave out --init's NGM route (a --conditioning suffix run from an NGM checkpoint); the rest is loaded"),
    Flag("--init-stats", "init.keep_stats", bool,
         "keep the --init (or --init-pi05) checkpoint's normalization (token bins, σ_Δ)"),
    Flag("--init-pi05", "init.pi05", Path,
         "start from an openpi / LeRobot pi0.5 PyTorch checkpoint directory (--config pi05; DIR#ASSET_ID)"),
    Flag("--init-pi05-asset", "init.pi05_asset", str, "the openpi asset id whose statistics --init-pi05 reads",
         metavar="ASSET_ID"),
    Flag("--text-tokenizer", "model.text_tokenizer", Path, "PaliGemma's SentencePiece model file (--config pi05)"),
    Flag("--fp16", "fp16", bool, "store the checkpoint weights as float16"),
    Flag("--bf16", "bf16", bool, "bfloat16 autocast of the forward passes (CUDA; also on CPU)"),
    Flag("--seed", "seed", int, "seed of the weights, the held-out split and the batch order"),
    Flag("--resume", "resume", bool, "continue from --out/train_state.pt (STAGE runs resume by themselves)"),
    Flag("--device", "device", str, "auto | cpu | cuda | cuda:N"),
    Flag("--threads", "threads", int, "torch CPU threads per process"),
    Flag("--shift-prob", "augment.shift_prob", float, "±1-step observation shift of planner windows"),
    Flag("--state-noise-prob", "augment.state_noise_prob", float, "share of planner windows with a perturbed state"),
    Flag("--state-noise-bins", "augment.state_noise_bins", int, "largest per-joint offset of that noise, bins"),
    Flag("--plan-noise-prob", "augment.plan_noise_prob", float, "share of teacher-forced plan blocks perturbed"),
    Flag("--plan-noise-bins", "augment.plan_noise_bins", int, "largest per-joint offset of that noise, bins"),
    Flag("--first-window-frac", "augment.first_window_frac", float, "share of each planner batch from first windows"),
    Flag("--self-feed-prob", "augment.self_feed_prob", float, "share of planner windows fed the planner's own blocks"),
    Flag("--object-weight", "readouts.object_weight", float, "weight of the plan positions' object read-out (0 = off)"),
    Flag("--object-vision-weight", "readouts.object_vision_weight", float,
         "weight of the image tokens' object read-out (0 = off)"),
    Flag("--object-yaw-weight", "readouts.object_yaw_weight", float, "weight of the grasp yaws in both read-outs"),
    Flag("--object-yaw-names", "readouts.object_yaw_names", list[str], "objects whose yaw is learned (default: all)",
         metavar="NAME"),
    Flag("--object-first-block", "readouts.object_first_block", bool, "plan read-out on the first plan block only"),
    Flag("--object-order", "readouts.object_order", str,
         "the plan read-out's objects: task (the task's order) | arm (left arm's first: objects.json arm_objects)"),
    Flag("--object-heads-from-init", "readouts.heads_from_init", bool,
         "start the read-out heads from the --init run's (its train_state.pt) instead of new ones"),
    Flag("--object-frames", "readouts.object_frames", int, "extra labelled frames per step for the image read-out"),
    Flag("--object-frames-pool", "data.pool", list[Path], "wayvla-sim-layouts files half of those frames come from",
         metavar="NPZ"),
    Flag("--reset-plans", "data.plan_pool", list[Path],
         "wayvla-sim-layouts --plans files: their layouts' first plans as extra planner windows", metavar="NPZ"),
    Flag("--vision-only", "trainable.vision_only", bool, "train the vision encoder alone, on the image read-out"),
    Flag("--freeze-vision", "trainable.freeze_vision", bool, "keep the --init checkpoint's vision encoder"),
    Flag("--image-size", "data.image_size", int, "camera size the demos are recorded at, px (make policy)"),
)
FLAG_BY_PATH = {f.path: f for f in FLAGS}


def add_flags(ap: argparse.ArgumentParser) -> None:
    """Every flag, with no default (argparse.SUPPRESS): what was given is what ``config_from_flags`` sets."""
    for f in FLAGS:
        dest = f.flag[2:].replace("-", "_")
        if f.kind is bool:
            ap.add_argument(f.flag, dest=dest, action="store_true", default=argparse.SUPPRESS,
                            help=f"{f.help} [{f.path}]")
            continue
        many = getattr(f.kind, "__origin__", None) is list
        typ = f.kind.__args__[0] if many else f.kind
        metavar = f.metavar or {int: "N", float: "X", Path: "PATH"}.get(typ, "NAME")
        ap.add_argument(f.flag, dest=dest, type=typ, nargs="+" if many else None, default=argparse.SUPPRESS,
                        metavar=metavar, help=f"{f.help} [{f.path}]")


def given_fields(ns: argparse.Namespace) -> dict[str, Any]:
    """{field path: value} of the flags in ``ns`` (lists as tuples)."""
    out = {}
    for f in FLAGS:
        dest = f.flag[2:].replace("-", "_")
        if hasattr(ns, dest):
            v = getattr(ns, dest)
            out[f.path] = tuple(v) if isinstance(v, list) else v
    return out


def config_from_flags(argv: list[str], base: TrainConfig | None = None) -> TrainConfig:
    """The config a flag-style command line describes (``base``'s fields where a flag is not given); the recorded
    ``command`` of a checkpoint reads back through this. Raises ConfigError."""
    ap = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    add_flags(ap)
    try:
        ns = ap.parse_args(argv)
    except (argparse.ArgumentError, SystemExit) as e:
        raise ConfigError(f"not a wayvla-train command line: {' '.join(argv)} ({e})") from None
    return apply_fields(base or TrainConfig(), given_fields(ns))


def apply_fields(cfg: TrainConfig, values: dict[str, Any]) -> TrainConfig:
    """``cfg`` with dotted fields replaced, the sections re-validated; ConfigError on a bad value."""
    try:
        return cfg.with_(**values)
    except TypeError as e:  # a value of the wrong type deep in a check
        raise ConfigError(str(e)) from None


def to_flags(cfg: TrainConfig) -> list[str]:
    """A flag-style command line (without the program name) of ``cfg``: the flags whose value differs from the
    default. ``config_from_flags(to_flags(cfg))`` gives ``cfg`` back for a config without data rules."""
    default, out = TrainConfig(), []
    for f in FLAGS:
        v, d = _get(cfg, f.path), _get(default, f.path)
        if v == d:
            continue
        if f.kind is bool:
            out.append(f.flag) if v else None
        elif isinstance(v, tuple):
            out += [f.flag, *map(str, v)]
        else:
            out += [f.flag, str(v)]
    return out


def _get(cfg: Any, path: str) -> Any:
    for p in path.split("."):
        cfg = getattr(cfg, p)
    return cfg

