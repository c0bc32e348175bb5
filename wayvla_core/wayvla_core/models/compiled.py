"""One inference function through ``torch.compile`` (``Compiled``) or exported to ONNX and run by ONNX Runtime
(``Exported``), with the eager function as its reference and fallback.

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

``Exported`` does the same for a module whose forward takes tensors only and writes nothing in place (its weights
and constants bound into it: ``torch.onnx.export``, the dynamo exporter, keeps them as initializers): ONNX Runtime
runs the graph with its own kernels and a dispatch cost of about a microsecond an op, where eager PyTorch pays
several. The weights are baked in, so the key must change when they do.
"""

from __future__ import annotations

import contextlib
import io
import logging
import time
import warnings
from collections.abc import Callable, Hashable, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch


class StackedCache(NamedTuple):
    """A ``KVCache``'s K and V as a compiled function takes them: [depth, B, KVH, capacity, hd] each (``ks[i]`` is
    layer i's, as in ``KVCache``): two inputs written in place, not 2 x depth views of them."""

    ks: torch.Tensor
    vs: torch.Tensor


class PrefixKV(NamedTuple):
    """The K and V cached so far, [depth, B, KVH, P, hd] each: a pass concatenates its own tokens' K/V to them and
    writes nothing in place (what an exported graph takes: an in-place write becomes a scatter over the whole cache,
    which cost ONNX Runtime more than the step's matrix products). ``new``, where given, collects each layer's
    (k, v) of the pass's tokens, for the caller to write into its cache."""

    ks: torch.Tensor
    vs: torch.Tensor
    new: list[tuple[torch.Tensor, torch.Tensor]] | None = None


def _close(got: torch.Tensor | tuple, ref: torch.Tensor | tuple, tolerance: float) -> tuple[bool, float, float]:
    """Whether ``got`` is ``ref`` within ``tolerance`` (or 4 ulps of ref's largest value), output by output."""
    if isinstance(ref, torch.Tensor):
        got, ref = (got,), (ref,)
    err = max(float((g.float() - r.float()).abs().max()) for g, r in zip(got, ref, strict=True))
    tol = max(max(tolerance, 4 * torch.finfo(r.dtype).eps * float(r.float().abs().max())) for r in ref)
    return err <= tol, err, tol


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
        ok, err, tol = _close(got, ref, self.TOLERANCE)
        if not ok:
            self.eager_only = True
            self.status = f"eager: the compiled function differs from the eager one by {err:.2e} (> {tol:.1e})"
            return ref
        self.fn, self.key = fn, key
        self.status = f"compiled for {self.describe(key)} in {self.compile_s:.1f} s (max diff {err:.1e})"
        return ref


class Exported:
    """A tensors-only module (one output or a tuple) exported to ONNX for the key of its first call and run by ONNX
    Runtime (CPU), checked against its eager forward: ``Compiled``'s contract (see the module docstring).

    ``pick(key, build)`` returns the function to call with the module's tensor inputs, or None where the caller's
    eager path should run (another key, or the export failed or disagreed: ``status`` says why); ``build()`` makes the
    module for ``key`` (only on the first call). ``dynamic(args)`` maps input names to {dim: torch.export.Dim} for
    the sizes that vary within a key; ``threads``: ONNX Runtime's intra-op threads (default: torch's)."""

    TOLERANCE = Compiled.TOLERANCE

    def __init__(self, dynamic: Callable[[tuple], dict[str, dict[int, Any]]] = lambda a: {},
                 describe: Callable[[Hashable], str] = str, threads: int | None = None) -> None:
        self.dynamic, self.describe, self.threads = dynamic, describe, threads
        self.fn: Callable | None = None
        self.key: Hashable | None = None
        self.status = "not exported yet (the first call exports)"
        self.eager_only = False
        self.compile_s = 0.0

    def pick(self, key: Hashable, build: Callable[[], torch.nn.Module]) -> Callable | None:
        if self.fn is not None:
            return self.fn if key == self.key else None
        if self.eager_only:
            return None
        return lambda *args: self._first(key, build(), *args)

    def _first(self, key: Hashable, module: torch.nn.Module, *args: torch.Tensor) -> torch.Tensor:
        t0 = time.perf_counter()
        try:
            run = self._export(module, args)
            got = run(*args)
        except Exception as e:  # noqa: BLE001 - no onnxruntime, an op the exporter lacks: the eager path still works
            self.eager_only = True
            self.status = f"eager: the ONNX export failed ({type(e).__name__}: {str(e).strip().splitlines()[0][:200]})"
            return module(*args)
        self.compile_s = time.perf_counter() - t0
        ref = module(*args)
        ok, err, tol = _close(got, ref, self.TOLERANCE)
        if not ok:
            self.eager_only = True
            self.status = f"eager: ONNX Runtime's result differs from the eager one by {err:.2e} (> {tol:.1e})"
            return ref
        self.fn, self.key = run, key
        self.status = f"ONNX Runtime for {self.describe(key)}, exported in {self.compile_s:.1f} s (max diff {err:.1e})"
        return ref

    def _export(self, module: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> Callable[..., torch.Tensor]:
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise RuntimeError("onnxruntime is not installed (requirements.txt has it: make setup)") from e
        names = list(module.forward.__code__.co_varnames[1: 1 + len(args)])
        shapes = {n: self.dynamic(args).get(n) for n in names}
        # the exporter narrates each phase on stdout and warns of torchvision's missing ops: quiet, a node's log
        # gets the status line instead
        quiet = logging.getLogger("torch.onnx")
        level = quiet.level
        quiet.setLevel(logging.ERROR)
        try:
            with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings(), torch.inference_mode(False), \
                    torch.no_grad():
                warnings.simplefilter("ignore")
                program = torch.onnx.export(module.eval(), tuple(a.clone() for a in args), input_names=names,
                                            dynamic_shapes=shapes, dynamo=True, optimize=True, verbose=False)
        finally:
            quiet.setLevel(level)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads or torch.get_num_threads()
        opts.inter_op_num_threads = 1
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # a shared machine: no busy waits
        sess = ort.InferenceSession(program.model_proto.SerializeToString(), opts,
                                    providers=["CPUExecutionProvider"])
        inputs = [i.name for i in sess.get_inputs()]
        if inputs != names:
            raise RuntimeError(f"the exported graph takes {inputs}, not {names}")

        def run(*tensors: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
            feed = {n: np.ascontiguousarray(t.detach().numpy()) for n, t in zip(names, tensors, strict=True)}
            outs = [torch.from_numpy(o) for o in sess.run(None, feed)]
            return outs[0] if len(outs) == 1 else tuple(outs)

        return run
