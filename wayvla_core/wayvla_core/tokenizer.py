"""Waypoint tokenizer (paper §4.1): 338 ids at the tail of the backbone vocabulary.

Layout, with ``base = vocab_size - 338``:

    base + 0 .. base + 299   value bins, shared by every configuration slot (each dimension normalized first)
    base + 300 / base + 301  gripper open / closed
    base + 302 + c           duration code c, c in 0..33: 0 = end of plan, 1..32 = steps, 33 = current-state input
    base + 336               <wp>
    base + 337               <dur>

In PaliGemma's 257,152-id vocabulary (the ``pi05`` layout; 256,000 SentencePiece text pieces, then ``<loc0000>`` ..
``<loc1023>`` at 256,000 .. 257,023 and ``<seg000>`` .. ``<seg127>`` at 257,024 .. 257,151) ``base`` is 256,814: the
338 waypoint ids take over ``<loc0814>`` .. ``<loc1023>`` (value bins 0..209 = loc0814..loc1023) and ``<seg000>`` ..
``<seg127>`` (value bins 210..299, gripper, duration codes, ``<wp>`` = 257,150 = ``<seg126>``, ``<dur>`` = 257,151 =
``<seg127>``): detection / segmentation tokens that instruction text never produces (the instruction tokenizer
refuses one spelled out literally), so instructions and plans never share an id, and the planner's tied LM head
reuses those pretrained embedding rows. Our own configs (byte-level text, ``models/text.py``) have
``vocab_size = 260 + 338``, the same tail.

A block is ``<wp> q_1..q_n g_1..g_k <dur> d`` (``profile.block_len`` ids). Slot families per block position
are ``'wp' | 'value' | 'gripper' | 'dur' | 'duration'``; ``slot_mask(position)`` gives the boolean vocabulary
mask the planner applies to logits so that every decoded plan is syntactically valid.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from wayvla_core.profiles import RobotProfile
from wayvla_core.types import Waypoint

N_RESERVED = 338
N_DURATION_CODES = 34
END_CODE = 0
STATE_CODE = 33
FAMILIES = ("wp", "value", "gripper", "dur", "duration")


def reserved_ids(vocab_size: int) -> range:
    """The 338 waypoint ids of a ``vocab_size``-id backbone: the tail, ``vocab_size - 338`` .. ``vocab_size - 1``."""
    if vocab_size <= N_RESERVED:
        raise ValueError(f"vocab_size must exceed the {N_RESERVED} reserved ids, got {vocab_size}")
    return range(vocab_size - N_RESERVED, vocab_size)


@dataclass
class NormStats:
    """Per-dimension 1st/99th percentiles; ``normalize`` maps [q01, q99] to [-1, 1] and clips.

    Quantiles rather than min/max (as openpi's pi0.5 quantile normalization does): a single outlier frame
    (a glitch, a recovery motion, a wrapped angle) would otherwise stretch min/max and waste most of the 300
    bins on values that almost never occur, coarsening every other waypoint. Values beyond [q01, q99] are
    clipped, i.e. encoded with the edge bin.
    """

    q01: np.ndarray  # (dim,)
    q99: np.ndarray  # (dim,)

    def __post_init__(self) -> None:
        self.q01 = np.asarray(self.q01, dtype=np.float64).reshape(-1)
        self.q99 = np.asarray(self.q99, dtype=np.float64).reshape(-1)
        if self.q01.shape != self.q99.shape:
            raise ValueError(f"q01 {self.q01.shape} and q99 {self.q99.shape} must have the same shape")
        if not (np.all(np.isfinite(self.q01)) and np.all(np.isfinite(self.q99))):
            raise ValueError("normalization statistics must be finite")
        if np.any(self.q99 < self.q01):
            raise ValueError("normalization statistics need q99 >= q01 in every dimension")

    @property
    def dim(self) -> int:
        return self.q01.shape[0]

    @property
    def scale(self) -> np.ndarray:
        """Half the normalized range in original units (eps keeps constant dimensions well defined)."""
        return (self.q99 - self.q01 + 1e-6) / 2.0

    @classmethod
    def from_data(cls, x: np.ndarray) -> NormStats:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"NormStats.from_data needs an (N, dim) array with N >= 1, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("NormStats.from_data got non-finite values")
        return cls(np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0))

    def _check(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected last dimension {self.dim}, got shape {x.shape}")
        return x

    def normalize(self, x: np.ndarray) -> np.ndarray:
        x = self._check(x)
        return np.clip((x - self.q01) / self.scale - 1.0, -1.0, 1.0)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        y = self._check(y)
        return (y + 1.0) * self.scale + self.q01

    def to_dict(self) -> dict[str, list[float]]:
        return {"q01": self.q01.tolist(), "q99": self.q99.tolist()}

    @classmethod
    def for_profile(cls, q01, q99, profile: RobotProfile, source: str) -> NormStats:
        """Quantile statistics read from a checkpoint (openpi's ``norm_stats.json``, LeRobot's normalizer state) for
        a robot: one value per joint of the action vector, else a ValueError naming ``source``, both sizes and the
        joints. The formula is openpi's quantile normalization, (x - q01) / (q99 - q01 + 1e-6) * 2 - 1."""
        q01 = np.asarray(q01, dtype=np.float64).reshape(-1)
        q99 = np.asarray(q99, dtype=np.float64).reshape(-1)
        if q01.shape != q99.shape:
            raise ValueError(f"{source}: q01 has {q01.shape[0]} values, q99 {q99.shape[0]}")
        if q01.shape[0] != profile.action_dim:
            raise ValueError(
                f"{source}: the statistics have {q01.shape[0]} dims, robot profile {profile.name!r} has "
                f"{profile.action_dim} joints ({profile.n_config} + {profile.n_gripper} grippers: "
                f"{', '.join(profile.joint_names)}); these statistics are of another robot. Use the checkpoint's "
                "statistics of this robot, or fine-tune on this robot's demonstrations (wayvla-train computes "
                "them from the bags)")
        try:
            return cls(q01, q99)
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        try:
            return cls(np.asarray(d["q01"]), np.asarray(d["q99"]))
        except KeyError as e:
            raise ValueError(f"normalization statistics need keys 'q01' and 'q99', missing {e}") from None


class WaypointTokenizer:
    """Maps waypoints to token ids and back, and gives the per-slot token families.

    ``stats`` holds either n_config dimensions or action_dim dimensions (then only the first n_config, the
    configuration part, are used for the bins).
    """

    def __init__(self, profile: RobotProfile, stats: NormStats, vocab_size: int = 257152, n_bins: int = 300):
        if n_bins != 300:
            raise ValueError("the reserved layout has exactly 300 value bins (paper §4.1); n_bins must be 300")
        if vocab_size <= N_RESERVED:
            raise ValueError(f"vocab_size must exceed the {N_RESERVED} reserved ids, got {vocab_size}")
        if stats.dim not in (profile.n_config, profile.action_dim):
            raise ValueError(
                f"stats have {stats.dim} dimensions; profile {profile.name!r} needs {profile.n_config} "
                f"(configuration) or {profile.action_dim} (action)"
            )
        if stats.dim != profile.n_config:
            stats = NormStats(stats.q01[: profile.n_config], stats.q99[: profile.n_config])
        self.profile = profile
        self.stats = stats
        self.vocab_size = vocab_size
        self.n_bins = n_bins
        self.base = vocab_size - N_RESERVED
        self.value_ids = self.base + np.arange(n_bins)
        self.gripper_open_id = self.base + 300
        self.gripper_closed_id = self.base + 301
        self.duration_ids = self.base + 302 + np.arange(N_DURATION_CODES)
        self.WP_ID = self.base + 336
        self.DUR_ID = self.base + 337
        self._families = (
            ["wp"] + ["value"] * profile.n_config + ["gripper"] * profile.n_gripper + ["dur", "duration"]
        )

    def to_dict(self) -> dict:
        """What a checkpoint stores to rebuild this tokenizer exactly."""
        return {"profile": self.profile.name, "vocab_size": self.vocab_size, "n_bins": self.n_bins,
                "stats": self.stats.to_dict()}

    @classmethod
    def from_dict(cls, d: dict, profile: RobotProfile | None = None) -> WaypointTokenizer:
        from wayvla_core.profiles import get_profile

        try:
            prof = profile or get_profile(d["profile"])
            return cls(prof, NormStats.from_dict(d["stats"]), vocab_size=int(d["vocab_size"]),
                       n_bins=int(d.get("n_bins", 300)))
        except KeyError as e:
            raise ValueError(f"tokenizer dict lacks {e}; expected keys profile, vocab_size, stats") from None

    # --- values -------------------------------------------------------------------------------------------
    def encode_values(self, q: np.ndarray) -> np.ndarray:
        """(..., n_config) configuration -> (...,) bin indices 0..299 (not yet offset by ``base``)."""
        y = self.stats.normalize(q)
        return np.clip(np.floor((y + 1.0) / 2.0 * self.n_bins), 0, self.n_bins - 1).astype(np.int64)

    def decode_values(self, bins: np.ndarray) -> np.ndarray:
        """Bin indices -> bin centres in original units."""
        bins = np.asarray(bins)
        if np.any((bins < 0) | (bins >= self.n_bins)):
            raise ValueError(f"bin indices must lie in [0, {self.n_bins})")
        return self.stats.unnormalize(-1.0 + (bins + 0.5) * 2.0 / self.n_bins)

    def quantization_error_bound(self) -> np.ndarray:
        """(n_config,) largest |decode(encode(x)) - x| in original units, for x within [q01, q99]."""
        return self.stats.scale / self.n_bins  # half a bin: (2 / n_bins) / 2 in normalized units

    # --- blocks -------------------------------------------------------------------------------------------
    def _block(self, q: np.ndarray, gripper_closed: np.ndarray, code: int) -> list[int]:
        p = self.profile
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        g = np.asarray(gripper_closed, dtype=bool).reshape(-1)
        if q.shape[0] != p.n_config:
            raise ValueError(f"waypoint q has {q.shape[0]} entries; profile {p.name!r} needs {p.n_config}")
        if g.shape[0] != p.n_gripper:
            raise ValueError(f"gripper_closed has {g.shape[0]} entries; profile {p.name!r} needs {p.n_gripper}")
        if not np.all(np.isfinite(q)):
            raise ValueError("waypoint q must be finite")
        vals = (self.base + self.encode_values(q)).tolist()
        grip = [self.gripper_closed_id if c else self.gripper_open_id for c in g]
        return [self.WP_ID, *vals, *grip, self.DUR_ID, int(self.duration_ids[code])]

    def encode_block(self, wp: Waypoint, allow_33: bool = False) -> list[int]:
        """``allow_33``: a duration of 33 is encoded as code 33, as arises for the first target of a training
        window whose observation was shifted by -1 step (paper §4.1); otherwise durations must be 1..D."""
        d = int(wp.duration)
        hi = STATE_CODE if allow_33 else self.profile.max_duration
        if not 1 <= d <= hi:
            raise ValueError(f"waypoint duration must be in 1..{hi}, got {d}")
        return self._block(wp.q, wp.gripper_closed, d)

    def end_block(self, last: Waypoint) -> list[int]:
        """The terminal d = 0 block; its value slots repeat ``last`` (the final waypoint, or the current state
        when the plan has no executable waypoint) so that its targets are deterministic and well-formed."""
        return self._block(last.q, last.gripper_closed, END_CODE)

    def encode_plan(self, waypoints: Sequence[Waypoint], ends: bool, current: Waypoint | None = None,
                    allow_33_first: bool = False) -> list[int]:
        """Blocks of ``waypoints``, then, if ``ends``, a d = 0 block repeating the last waypoint's values.

        With no waypoints and ``ends``, the end block repeats ``current`` (e.g. the state at the window start),
        which must then be given. ``allow_33_first`` lets the first block carry code 33 (a -1 shifted window).
        """
        ids: list[int] = []
        for k, wp in enumerate(waypoints):
            ids += self.encode_block(wp, allow_33=allow_33_first and k == 0)
        if ends:
            last = waypoints[-1] if len(waypoints) else current
            if last is None:
                raise ValueError("encode_plan with no waypoints and ends=True needs `current` for the end block")
            ids += self.end_block(last)
        return ids

    def state_block(self, state: np.ndarray, gripper_closed: np.ndarray) -> list[int]:
        """The discretized current state for the planner prefix: a block with duration code 33, same bins.

        ``state`` is (action_dim,) (config then gripper widths) or (n_config,); only the configuration is binned,
        the grippers come from ``gripper_closed``.
        """
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if state.shape[0] not in (self.profile.n_config, self.profile.action_dim):
            raise ValueError(
                f"state has {state.shape[0]} entries; expected {self.profile.action_dim} or {self.profile.n_config}"
            )
        return self._block(state[: self.profile.n_config], gripper_closed, STATE_CODE)

    def decode_block(self, ids: Sequence[int]) -> Waypoint | None:
        """One block of ids -> Waypoint, or None for an end block (d = 0). A code 33 is clamped to D = 32."""
        p = self.profile
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.shape[0] != p.block_len:
            raise ValueError(f"a block has {p.block_len} ids for profile {p.name!r}, got {ids.shape[0]}")
        bad = [i for i in range(p.block_len) if not self.slot_mask_small(i, int(ids[i]))]
        if bad:
            i = bad[0]
            raise ValueError(f"block position {i} expects a {self._families[i]!r} token, got id {int(ids[i])}")
        nc, ng = p.n_config, p.n_gripper
        q = self.decode_values(ids[1 : 1 + nc] - self.base)
        g = ids[1 + nc : 1 + nc + ng] == self.gripper_closed_id
        code = int(ids[-1] - self.duration_ids[0])
        if code == END_CODE:
            return None
        return Waypoint(q=q, gripper_closed=g, duration=min(code, p.max_duration))

    def decode_plan(self, ids: Sequence[int]) -> tuple[list[Waypoint], bool]:
        """Ids of whole blocks -> (waypoints before the first end block, whether an end block was found)."""
        ids = list(ids)
        L = self.profile.block_len
        if len(ids) % L:
            raise ValueError(f"plan length {len(ids)} is not a multiple of the block length {L}")
        wps: list[Waypoint] = []
        for k in range(0, len(ids), L):
            wp = self.decode_block(ids[k : k + L])
            if wp is None:
                return wps, True
            wps.append(wp)
        return wps, False

    # --- families and masks -------------------------------------------------------------------------------
    def slot_families(self) -> list[str]:
        return list(self._families)

    def family_ids(self, family: str) -> np.ndarray:
        if family == "wp":
            return np.array([self.WP_ID])
        if family == "value":
            return self.value_ids.copy()
        if family == "gripper":
            return np.array([self.gripper_open_id, self.gripper_closed_id])
        if family == "dur":
            return np.array([self.DUR_ID])
        if family == "duration":
            return self.duration_ids.copy()
        raise ValueError(f"unknown token family {family!r}; families: {', '.join(FAMILIES)}")

    def family_mask(self, family: str) -> np.ndarray:
        m = np.zeros(self.vocab_size, dtype=bool)
        m[self.family_ids(family)] = True
        return m

    def slot_mask(self, position: int) -> np.ndarray:
        """(vocab_size,) bool: the ids allowed at ``position`` (0..block_len-1) of a block."""
        if not 0 <= position < self.profile.block_len:
            raise ValueError(f"block position must be in 0..{self.profile.block_len - 1}, got {position}")
        return self.family_mask(self._families[position])

    def slot_mask_small(self, position: int, token_id: int) -> bool:
        """Whether ``token_id`` is allowed at ``position`` (without building a vocabulary-sized mask)."""
        return bool(np.any(self.family_ids(self._families[position]) == token_id))

    def family_masks(self) -> np.ndarray:
        """(block_len, vocab_size) bool: ``slot_mask`` for every position of a block."""
        return np.stack([self.slot_mask(i) for i in range(self.profile.block_len)])
