"""The one grammar naming a policy, for every CLI (``--checkpoint``) and node (``checkpoint:=``).

- ``""``                         the bundled default checkpoint (``wayvla_core/checkpoints/default``)
- a directory path               a checkpoint written by wayvla_core (``wayvla-train``, ``wayvla-average``), or a
                                 pi0.5 checkpoint: openpi's PyTorch export or a LeRobot ``pi05`` policy directory,
                                 loaded for the robot profile the caller names (``checkpoint.load_pi05_checkpoint``:
                                 its norm stats, PaliGemma's tokenizer, the action dims sliced from 32)
- ``DIR#ASSET_ID``               an openpi directory holding statistics of several robots
                                 (``assets/<ASSET_ID>/norm_stats.json``): the one to use
- ``random:<config>[:<mode>]``   a randomly initialized model of a config (``tiny``, ``small``, ...), conditioning
                                 ``ngm`` (default), ``suffix`` or ``naive``: plumbing tests and smoke runs
- ``python:MODULE:FUNCTION``     ``FUNCTION(roles, profile, seed) -> {role: policy}``, a policy plugged in from
                                 outside (a remote or a scripted one); nodes only, it has no model to evaluate

Asking for both roles at once (co-located mode) gives a planner and an executor that share one model and its lock.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROLES = ("planner", "executor")
MODES = ("ngm", "suffix", "naive")
GRAMMAR = ("'' (the bundled default), a checkpoint directory (wayvla, or an openpi / LeRobot pi0.5 one, "
           "DIR[#ASSET_ID]), random:<config>[:ngm|suffix|naive] or python:MODULE:FUNCTION")


class PolicySpecError(ValueError):
    """The spec names nothing that can be loaded; the message says what was wrong and what to write instead."""


@dataclass(frozen=True)
class PolicySpec:
    kind: str  # "path" | "pi05" | "random" | "python"
    path: Path | None = None
    layout: str = ""  # pi05: "openpi" | "lerobot" (checkpoint.checkpoint_kind)
    asset: str | None = None  # pi05 (openpi): the asset id of the statistics
    config: str = ""
    mode: str | None = None
    module: str = ""
    function: str = ""


@dataclass
class PolicyInfo:
    spec: str
    config: str
    conditioning: str
    decoder: str
    metadata: dict = field(default_factory=dict)


def default_checkpoint() -> Path | None:
    """The bundled default checkpoint directory, if it is installed (the source tree's, not colcon's copy)."""
    cand = Path(__file__).resolve().parent / "checkpoints" / "default"
    return cand.resolve() if cand.is_dir() and any(cand.iterdir()) else None


def parse(spec: str) -> PolicySpec:
    s = spec.strip()
    if s.startswith("python:"):
        parts = s.split(":", 2)
        if len(parts) != 3 or not all(parts[1:]):
            raise PolicySpecError(f"policy {spec!r}: expected python:MODULE:FUNCTION")
        return PolicySpec("python", module=parts[1], function=parts[2])
    if s.startswith("random:"):
        config, _, mode = s[len("random:"):].partition(":")
        if not config or (mode and mode not in MODES):
            raise PolicySpecError(f"policy {spec!r}: expected random:<config>[:{'|'.join(MODES)}]")
        return PolicySpec("random", config=config, mode=mode or None)
    if s in ("tiny",) or s.startswith("random-"):
        new = "random:" + (s if s == "tiny" else s[len("random-"):])
        raise PolicySpecError(f"policy {spec!r}: this spelling is gone; write {new!r}")
    if s == "":
        path = default_checkpoint()
        if path is None:
            raise PolicySpecError("no bundled default checkpoint is installed (wayvla_core/checkpoints/default); "
                                  "run `make policy`, or give a checkpoint directory or random:tiny")
        return PolicySpec("path", path=path)
    path, asset = s, None
    if "#" in s and not Path(s).is_dir():
        path, _, asset = s.rpartition("#")
        if not asset:
            raise PolicySpecError(f"policy {spec!r}: '#' must be followed by an asset id (DIR#ASSET_ID)")
    if not Path(path).is_dir():
        raise PolicySpecError(f"policy {spec!r} is not a checkpoint directory; expected {GRAMMAR}")
    from wayvla_core.checkpoint import WAYVLA, CheckpointError, checkpoint_kind

    try:
        kind = checkpoint_kind(path)
    except (CheckpointError, OSError) as e:
        raise PolicySpecError(f"policy {spec!r}: {e}") from None
    if kind == WAYVLA:
        if asset is not None:
            raise PolicySpecError(f"policy {spec!r}: '#{asset}' names an openpi asset id; {path} is a wayvla "
                                  "checkpoint")
        return PolicySpec("path", path=Path(path))
    return PolicySpec("pi05", path=Path(path), layout=kind, asset=asset)


def load_model(spec: str, profile: str = "dual_arm", seed: int = 0):
    """The WayvlaModel a spec names (eval mode), and its checkpoint metadata."""
    from wayvla_core.checkpoint import load_checkpoint
    from wayvla_core.policy import random_init

    p = parse(spec)
    if p.kind == "python":
        raise PolicySpecError(f"policy {spec!r}: a python: policy has no model here; give a checkpoint directory")
    if p.kind == "random":
        try:
            return random_init(p.config, profile, conditioning=p.mode, seed=seed), {"random_init": True}
        except (KeyError, ValueError) as e:
            raise PolicySpecError(f"policy {spec!r}: {e}") from None
    if p.kind == "pi05":
        import sys

        from wayvla_core.checkpoint import CheckpointError, load_pi05_checkpoint

        try:
            model = load_pi05_checkpoint(p.path, profile, asset_id=p.asset)
        except (CheckpointError, OSError, RuntimeError, ValueError) as e:
            raise PolicySpecError(f"policy {spec!r}: {e}") from None
        for line in model.load_report:  # what was loaded, dropped and kept at init: the node's log shows it
            print(f"wayvla: {line}", file=sys.stderr, flush=True)
        return model, dict(model.checkpoint_metadata)
    model = load_checkpoint(p.path)
    return model, dict(getattr(model, "checkpoint_metadata", {}) or {})


def load_policy(spec: str, decoder: str | None = None, seed: int = 0, profile: str = "dual_arm"):
    """(Planner, Executor sharing its model, PolicyInfo): what evaluation and takeover demos run."""
    from wayvla_core.policy import Executor, Planner

    model, meta = load_model(spec, profile=profile, seed=seed)
    dec = decoder or meta.get("decoder") or "block_ar"
    planner = Planner(model, decoder=dec)
    executor = Executor.sharing(planner, seed=seed)
    return planner, executor, PolicyInfo(spec, model.cfg.name, model.cfg.conditioning, dec, meta)


def load_policies(spec: str, roles: tuple[str, ...], profile: str = "dual_arm", seed: int = 0) -> dict[str, Any]:
    """{role: policy object} for ``roles`` (a non-empty subset of ROLES): what the nodes run."""
    bad = [r for r in roles if r not in ROLES]
    if bad or not roles:
        raise PolicySpecError(f"roles {roles} must be a non-empty subset of {ROLES}")
    p = parse(spec)
    if p.kind == "python":
        try:
            factory = getattr(importlib.import_module(p.module), p.function)
        except (ImportError, AttributeError) as e:
            raise PolicySpecError(f"policy {spec!r}: python:MODULE:FUNCTION is not importable here ({e})") from e
        made = factory(roles, profile, seed)
        missing = [r for r in roles if r not in made]
        if missing:
            raise PolicySpecError(f"policy {spec!r} returned no {missing}")
        return made
    from wayvla_core.policy import Executor, Planner

    out: dict[str, Any] = {}
    if "planner" in roles:
        out["planner"] = Planner(load_model(spec, profile, seed)[0])
    if "executor" in roles:
        out["executor"] = Executor.sharing(out["planner"], seed=seed) if "planner" in out \
            else Executor(load_model(spec, profile, seed)[0], seed=seed)
    return out
