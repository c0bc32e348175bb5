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
several. The weights are baked in, so the key must change when they do. An export is kept on disk
(``$WAYVLA_ONNX_CACHE``, default ``~/.cache/wayvla/onnx``; ``off``: none), named by a hash of what makes the graph:
the versions of torch and ONNX Runtime, this package's model code, the input shapes and every tensor and constant
the module bakes in. A later process with the same weights reads it (a fraction of a second, not seconds); the first
call still checks it against eager. The folder is kept under ``$WAYVLA_ONNX_CACHE_MB`` (default 2048): a new export
removes the least recently used ones beyond it (each checkpoint adds ~10-20 MB of ``small`` graphs).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import os
import tempfile
import time
import warnings
from collections.abc import Callable, Hashable, Sequence
from pathlib import Path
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
    got = (got,) if isinstance(got, torch.Tensor) else tuple(got)
    ref = (ref,) if isinstance(ref, torch.Tensor) else tuple(ref)
    if len(got) != len(ref):
        raise ValueError(f"it returns {len(got)} outputs, eager {len(ref)}")
    for i, (g, r) in enumerate(zip(got, ref, strict=True)):
        if tuple(g.shape) != tuple(r.shape):
            raise ValueError(f"its output {i} has shape {tuple(g.shape)}, eager's {tuple(r.shape)}")
    err = max(float((g.float() - r.float()).abs().max()) for g, r in zip(got, ref, strict=True))
    tol = max(max(tolerance, 4 * torch.finfo(r.dtype).eps * float(r.float().abs().max())) for r in ref)
    return err <= tol, err, tol


class _CheckedFirstCall:
    """What ``Compiled`` and ``Exported`` share: the first call makes the fast function, runs it, runs the eager one
    on the same inputs and keeps the fast one only if they agree; ``status`` says which runs and why."""

    TOLERANCE = 1e-4  # max |fast - eager| of the first call in float32 (rounding: ~1e-7); bf16 / fp16: 4 units
    # in the last place of the output's largest value (fusion rounds once, eager once per op)
    FAILED = MISMATCH = KEPT = ""  # the status lines: what failed, what disagreed, what runs

    def __init__(self, describe: Callable[[Hashable], str], status: str) -> None:
        self.describe, self.status = describe, status
        self.how = "made"  # the KEPT line's verb: how the fast function came about
        self.fn: Callable | None = None
        self.key: Hashable | None = None  # what it was made for
        self.eager_only = False  # making it failed or it disagreed: the eager path from now on
        self.compile_s = 0.0

    def _adopt(self, key: Hashable, make: Callable[[], Callable], eager: Callable, args: tuple) -> Any:
        """The first call: eager's result, whichever function is kept."""
        t0 = time.perf_counter()
        try:
            fn = make()
            got = fn(*args)
        except Exception as e:  # noqa: BLE001 - no compiler, no onnxruntime, an unsupported op: eager still works
            self.eager_only = True
            why = (str(e).strip().splitlines() or [""])[0][:200]
            self.status = self.FAILED.format(why=f"{type(e).__name__}: {why}")
            return eager(*args)
        self.compile_s = time.perf_counter() - t0
        ref = eager(*args)
        try:
            ok, err, tol = _close(got, ref, self.TOLERANCE)
        except Exception as e:  # noqa: BLE001 - results that cannot be compared: the eager path, and why
            self.eager_only = True
            self.status = self.FAILED.format(why=f"{type(e).__name__}: {str(e).strip()[:200]}")
            return ref
        if not ok:
            self.eager_only = True
            self.status = self.MISMATCH.format(err=err, tol=tol)
            return ref
        self.fn, self.key = fn, key
        self.status = self.KEPT.format(what=self.describe(key), s=self.compile_s, err=err, how=self.how)
        return ref


def status_line(fast: _CheckedFirstCall | None, what: str) -> str:
    """``fast``'s status as one part of a status line naming ``what`` runs: "<what> eager" where nothing was asked,
    the kept line (which names it) as it is, else "<what> <why not>"."""
    if fast is None:
        return f"{what} eager"
    return fast.status if fast.fn is not None else f"{what} {fast.status}"


class Compiled(_CheckedFirstCall):
    """``fn`` through ``torch.compile`` for the key of its first call (see the module docstring).

    ``dynamic(args)`` lists the (tensor, dim) of those arguments whose sizes vary within a key; ``describe(key)``
    names the key in ``status``."""

    FAILED = "eager: torch.compile failed ({why})"
    MISMATCH = "eager: the compiled function differs from the eager one by {err:.2e} (> {tol:.1e})"
    KEPT = "compiled for {what} in {s:.1f} s (max diff {err:.1e})"

    def __init__(self, fn: Callable, dynamic: Callable[[tuple], Sequence[tuple[torch.Tensor, int]]] = lambda a: (),
                 describe: Callable[[Hashable], str] = str) -> None:
        super().__init__(describe, "not compiled yet (the first call compiles)")
        self.eager, self.dynamic = fn, dynamic

    def pick(self, key: Hashable) -> Callable:
        """The function to call for ``key``: the compiled one, the first call's (which compiles), or ``fn``."""
        if self.fn is not None:
            return self.fn if key == self.key else self.eager
        if self.eager_only:
            return self.eager
        return lambda *args: self._first(key, *args)

    def _first(self, key: Hashable, *args: Any) -> Any:
        def make() -> Callable:
            for t, dim in self.dynamic(args):
                torch._dynamo.mark_dynamic(t, dim % t.dim())
            return torch.compile(self.eager, fullgraph=True)

        return self._adopt(key, make, self.eager, args)


class Exported(_CheckedFirstCall):
    """A tensors-only module (one output or a tuple) exported to ONNX for the key of its first call and run by ONNX
    Runtime (CPU), checked against its eager forward: ``Compiled``'s contract (see the module docstring).

    ``pick(key, build)`` returns the function to call with the module's tensor inputs, or None where the caller's
    eager path should run (another key, or the export failed or disagreed: ``status`` says why); ``build()`` makes the
    module for ``key`` (only on the first call). ``dynamic(args)`` maps input names to {dim: torch.export.Dim} for
    the sizes that vary within a key; ``threads``: ONNX Runtime's intra-op threads (default: torch's)."""

    MAX_BYTES = 2_000_000_000  # ONNX's protobuf file limit: a pi05-sized stack runs eager rather than try

    FAILED = "eager: the ONNX export failed ({why})"
    MISMATCH = "eager: ONNX Runtime's result differs from the eager one by {err:.2e} (> {tol:.1e})"
    KEPT = "ONNX Runtime for {what}, {how} in {s:.1f} s (max diff {err:.1e})"

    def __init__(self, dynamic: Callable[[tuple], dict[str, dict[int, Any]]] = lambda a: {},
                 describe: Callable[[Hashable], str] = str, threads: int | None = None) -> None:
        super().__init__(describe, "not exported yet (the first call exports)")
        self.dynamic, self.threads = dynamic, threads

    def pick(self, key: Hashable, build: Callable[[], torch.nn.Module]) -> Callable | None:
        if self.fn is not None:
            return self.fn if key == self.key else None
        if self.eager_only:
            return None
        return lambda *args: self._first(key, build(), *args)

    def _first(self, key: Hashable, module: torch.nn.Module, *args: torch.Tensor) -> Any:
        return self._adopt(key, lambda: self._export(module, args), module, args)

    def _export(self, module: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> Callable[..., torch.Tensor]:
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise RuntimeError("onnxruntime is not installed (requirements.txt has it: make setup)") from e
        devices = sorted({str(a.device) for a in args if a.device.type != "cpu"})
        if devices:  # the CPU provider; a GPU's passes run eager (bench/gpu.py)
            raise RuntimeError(f"ONNX Runtime runs on the CPU here; the inputs are on {', '.join(devices)}")
        half = sorted({str(a.dtype).removeprefix("torch.") for a in args if a.dtype in (torch.bfloat16, torch.float16)})
        if half:  # its CPU kernels (Mul, Sub, Conv, ...) have no such types: an export would fail after seconds
            raise RuntimeError(f"ONNX Runtime's CPU kernels do not take {', '.join(half)}; float32 models export")
        size = getattr(module, "nbytes", lambda: 0)()
        if size > self.MAX_BYTES:
            raise RuntimeError(f"the graph's weights ({size / 1e9:.1f} GB) exceed ONNX's 2 GB file limit")
        names = list(module.forward.__code__.co_varnames[1: 1 + len(args)])
        dynamic = self.dynamic(args)
        shapes = {n: dynamic.get(n) for n in names}
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads or torch.get_num_threads()
        opts.inter_op_num_threads = 1
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # a shared machine: no busy waits
        limit = cache_limit() if cache_dir() is not None else 0  # a bad setting fails here, before the export
        try:
            path = cache_file(module, args, shapes)
        except Exception:  # noqa: BLE001 - a graph whose constants cannot be hashed is exported, not kept
            path = None
        sess = None
        if path is not None and path.is_file():
            try:
                sess = ort.InferenceSession(path.read_bytes(), opts, providers=["CPUExecutionProvider"])
                self.how = "read from the cache"
                with contextlib.suppress(OSError):  # used now: the last to be evicted
                    os.utime(path)
            except Exception:  # noqa: BLE001 - a truncated or foreign file: export anew and replace it
                sess = None
        if sess is None:
            model = self._export_proto(module, args, names, shapes)
            sess = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
            self.how = "exported"
            if path is not None:
                _write_atomically(path, model)
                evict(path.parent, limit, keep=path)
        inputs = [i.name for i in sess.get_inputs()]
        if inputs != names:
            raise RuntimeError(f"the exported graph takes {inputs}, not {names}")

        def run(*tensors: torch.Tensor | np.ndarray) -> torch.Tensor | tuple[torch.Tensor, ...]:
            # arrays pass as they are: a caller feeding the same inputs call after call converts them once
            feed = {n: t if isinstance(t, np.ndarray) else np.ascontiguousarray(t.detach().numpy())
                    for n, t in zip(names, tensors, strict=True)}
            outs = [torch.from_numpy(o) for o in sess.run(None, feed)]
            return outs[0] if len(outs) == 1 else tuple(outs)

        return run

    @staticmethod
    def _export_proto(module: torch.nn.Module, args: tuple[torch.Tensor, ...], names: list[str],
                      shapes: dict[str, Any]) -> bytes:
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
        return program.model_proto.SerializeToString()


def cache_dir() -> Path | None:
    """Where exports are kept: ``$WAYVLA_ONNX_CACHE`` (``off``, ``0`` or empty: nowhere), else
    ``$XDG_CACHE_HOME/wayvla/onnx`` (``~/.cache/wayvla/onnx``)."""
    v = os.environ.get("WAYVLA_ONNX_CACHE")
    if v is not None:
        return None if v.strip().lower() in ("", "0", "off", "none") else Path(v).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "wayvla" / "onnx"


def cache_limit() -> int:
    """The cache folder's size limit in bytes: ``$WAYVLA_ONNX_CACHE_MB`` (default 2048 MB)."""
    v = os.environ.get("WAYVLA_ONNX_CACHE_MB", "2048")
    try:
        mb = float(v)
    except ValueError:
        raise ValueError(f"WAYVLA_ONNX_CACHE_MB must be a number of megabytes, got {v!r}") from None
    if not mb >= 0:
        raise ValueError(f"WAYVLA_ONNX_CACHE_MB must be >= 0, got {v!r}")
    return int(mb * 2**20)


def evict(folder: Path, limit: int, keep: Path | None = None) -> None:
    """Remove the least recently used exports (by modification time: a read from the cache refreshes it) until the
    folder's ``*.onnx`` files fit in ``limit`` bytes; ``keep`` (the export just written) stays."""
    files = []
    for f in folder.glob("*.onnx"):
        with contextlib.suppress(OSError):  # another process may remove it meanwhile
            st = f.stat()
            files.append((st.st_mtime, st.st_size, f))
    total = sum(size for _, size, _ in files)
    for _, size, f in sorted(files, key=lambda e: e[0]):
        if total <= limit:
            break
        if keep is not None and f == keep:
            continue
        with contextlib.suppress(OSError):  # gone already (another process's eviction): counted as removed
            f.unlink()
        total -= size


def _baked(module: torch.nn.Module) -> list:
    """Every tensor and constant a tensors-only module's graph holds: its (and its submodules') parameters and
    buffers, its plain tensor and number attributes, and the ``baked()`` of what has one (a ``FastStack``)."""
    out: list = [type(module).__qualname__, *module.state_dict().items()]
    for name, v in sorted(vars(module).items()):
        if name.startswith("_"):  # nn.Module's own tables: state_dict has their tensors
            continue
        if isinstance(v, torch.Tensor | int | float | str | bool) or v is None:
            out.append((name, v))
        elif callable(getattr(v, "baked", None)):
            out.append((name, *v.baked()))
    return out


def _hash(h: Any, v: Any) -> None:
    if isinstance(v, tuple | list):
        h.update(f"({len(v)}".encode())
        for x in v:
            _hash(h, x)
    elif isinstance(v, torch.Tensor):
        t = v.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())
    else:
        h.update(repr(v).encode())


def cache_file(module: torch.nn.Module, args: tuple[torch.Tensor, ...], shapes: dict[str, Any]) -> Path | None:
    """The on-disk name of ``module``'s export for ``args`` (None where the cache is off)."""
    folder = cache_dir()
    if folder is None:
        return None
    import onnxruntime as ort

    h = hashlib.sha256()
    code = sorted(Path(__file__).parent.glob("*.py"))  # the graphs' code: wayvla_core.models
    _hash(h, [torch.__version__, ort.__version__, *(f.read_bytes() for f in code)])
    _hash(h, [(tuple(a.shape), str(a.dtype)) for a in args])
    _hash(h, sorted((n, sorted((d, repr(x)) for d, x in s.items())) for n, s in shapes.items() if s))
    _hash(h, _baked(module))
    return folder / f"{type(module).__name__}-{h.hexdigest()[:32]}.onnx"


def _write_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in its folder (a reader sees all of it or none); a cache
    that cannot be written (read-only home, full disk) is skipped."""
    with contextlib.suppress(OSError):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except OSError:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
