"""Latency injection for studies (no ROS): replay the paper's robot latencies on a fast model.

`mode="add"` sleeps the sampled delay after the real work; `mode="pad"` sleeps until the real work
plus the sleep reach the sampled total, so e.g. a 20 ms decode padded to 1094 ms replays Token-AR's
robot latency (Table 3A: Token-AR 1094 ms, Block-AR 125 ms, expert 160 ms). The delay is fixed
(`jitter_ms = 0`) or sampled from a normal distribution truncated at 0.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

MODES = ("add", "pad")


@dataclass
class LatencyInjection:
    delay_ms: float = 0.0
    jitter_ms: float = 0.0  # standard deviation of the sampled delay; 0 = fixed
    mode: str = "add"
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"latency injection mode {self.mode!r} is unknown; use one of {MODES}")
        if self.delay_ms < 0 or self.jitter_ms < 0:
            raise ValueError(f"injected delay {self.delay_ms} ms / jitter {self.jitter_ms} ms must be >= 0")
        self._rng = np.random.default_rng(self.seed)

    @property
    def active(self) -> bool:
        return self.delay_ms > 0 or self.jitter_ms > 0

    def sample_ms(self) -> float:
        if self.jitter_ms <= 0:
            return self.delay_ms
        return max(0.0, float(self._rng.normal(self.delay_ms, self.jitter_ms)))

    def sleep_after(self, work_s: float) -> float:
        """Sleep as configured after `work_s` seconds of real work; returns the injected delay, ms."""
        if not self.active:
            return 0.0
        target = self.sample_ms() / 1000.0
        extra = target if self.mode == "add" else max(0.0, target - work_s)
        if extra > 0:
            time.sleep(extra)
        return extra * 1000.0
