"""One inference function through ``torch.compile``, with the eager function as its reference and fallback.

Small inference calls (the expert's Euler steps: ``ActionExpert.compile_denoise``) spend more time in eager PyTorch's
per-op work than in their matrix products; inductor fuses their elementwise ops into C++ loops around the same
GEMMs. ``Compiled`` compiles on its first call (seconds; inductor caches the code on disk for later
processes), runs it, runs the eager function on the same inputs and keeps the compiled one only if they agree; a
failure to compile (no C++ compiler, an unsupported platform) or a mismatch leaves the eager function, and
``status`` says why. Afterwards a call whose key differs from the first one's runs eager: a live segment or plan
never waits for a recompile. Dimensions that vary between calls of one key (a prefix that follows the instruction's
length) are marked dynamic, so one compilation serves them all.

The functions must write the same outputs, in place or returned, whichever of the two runs (both are given the same
inputs on the first call: each must write before it reads what it writes).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Sequence
from typing import Any, NamedTuple

import torch


class StackedCache(NamedTuple):
    """A ``KVCache``'s K and V as a compiled function takes them: [depth, B, KVH, capacity, hd] each (``ks[i]`` is
    layer i's, as in ``KVCache``): two inputs written in place, not 2 x depth views of them."""

    ks: torch.Tensor
    vs: torch.Tensor


class Compiled:
    """``fn`` through ``torch.compile`` for the key of its first call (see the module docstring).

    ``dynamic(args)`` lists the (tensor, dim) of those arguments whose sizes vary within a key; ``describe(key)``
    names the key in ``status``."""

    TOLERANCE = 1e-4  # max |compiled - eager| of the first call in float32 (rounding: ~1e-7); bf16 / fp16: 4 units
    # in the last place of the output's largest value (fusion rounds once, eager once per op)

    def __init__(self, fn: Callable, dynamic: Callable[[tuple], Sequence[tuple[torch.Tensor, int]]] = lambda a: (),
                 describe: Callable[[Hashable], str] = str) -> None:
        self.eager, self.dynamic, self.describe = fn, dynamic, describe
        self.fn: Callable | None = None
        self.key: Hashable | None = None  # what it was compiled for
        self.status = "not compiled yet (the first call compiles)"
        self.eager_only = False  # compiling failed or disagreed: ``fn`` from now on
        self.compile_s = 0.0

    def pick(self, key: Hashable) -> Callable:
        """The function to call for ``key``: the compiled one, the first call's (which compiles), or ``fn``."""
        if self.fn is not None:
            return self.fn if key == self.key else self.eager
        if self.eager_only:
            return self.eager
        return lambda *args: self._first(key, *args)

    def _first(self, key: Hashable, *args: Any) -> Any:
        t0 = time.perf_counter()
        try:
            for t, dim in self.dynamic(args):
                torch._dynamo.mark_dynamic(t, dim % t.dim())
            fn = torch.compile(self.eager, fullgraph=True)
            got = fn(*args)
        except Exception as e:  # noqa: BLE001 - no compiler, an unsupported platform: the eager function still works
            self.eager_only = True
            self.status = f"eager: torch.compile failed ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
            return self.eager(*args)
        self.compile_s = time.perf_counter() - t0
        ref = self.eager(*args)
        err = float((got.float() - ref.float()).abs().max())
        tol = max(self.TOLERANCE, 4 * torch.finfo(ref.dtype).eps * float(ref.float().abs().max()))
        if not err <= tol:
            self.eager_only = True
            self.status = f"eager: the compiled function differs from the eager one by {err:.2e} (> {tol:.1e})"
            return ref
        self.fn, self.key = fn, key
        self.status = f"compiled for {self.describe(key)} in {self.compile_s:.1f} s (max diff {err:.1e})"
        return ref
