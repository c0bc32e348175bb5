"""The one place the nodes create policy objects (no ROS).

`checkpoint` parameter values:
- ""            the bundled default checkpoint if one is installed, else a random-init `tiny` policy
- "tiny"        a random-init `tiny` policy (plumbing tests before a trained checkpoint exists)
- a directory   a checkpoint written by wayvla_core (Planner/Executor.from_checkpoint)
- "python:MODULE:FUNCTION"  FUNCTION(roles, profile, seed) -> {role: object}, a policy plugged in from
                outside (e.g. a remote policy, or a scripted one in tests); it must implement the same
                interface: `plan(observation, instruction, decoder)` / `actions(observation, instruction,
                state, waypoint, noise)`.
Asking for both roles at once (co-located mode) gives a planner and an executor that share one model.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

ROLES = ("planner", "executor")


class PolicyLoadError(RuntimeError):
    """The checkpoint parameter names nothing that can be loaded."""


def resolve_cameras(policy: Any, cameras: list[str]) -> list[str]:
    """The cameras a node feeds its policy: its `cameras` parameter, which must name the cameras the policy reads
    (its model's, or a ``cameras`` attribute of a policy without one), in their order; empty = the policy's own (a
    checkpoint knows which cameras it was trained on)."""
    from wayvla_ros.params import ParameterError

    wanted = getattr(policy, "cameras", None)
    if wanted is None:
        wanted = getattr(getattr(getattr(policy, "model", None), "cfg", None), "cameras", None)
    if not cameras:
        if wanted is None:
            raise ParameterError("parameter 'cameras' is empty (= the model's cameras) but this policy does not say "
                                 "which cameras it reads; set cameras:='[\"external\", ...]'")
        return list(wanted)
    if wanted is not None and tuple(cameras) != tuple(wanted):
        raise ParameterError(f"parameter 'cameras' is {json.dumps(list(cameras))} but the policy's model reads "
                             f"{json.dumps(list(wanted))}; set cameras:='{json.dumps(list(wanted))}' or leave it "
                             f"empty")
    return list(cameras)


def default_checkpoint() -> Path | None:
    """The bundled default checkpoint directory, if it is installed."""
    try:
        import wayvla_core
    except ImportError:
        return None
    for cand in (Path(wayvla_core.__file__).parent / "checkpoints" / "default",):
        if cand.is_dir() and any(cand.iterdir()):
            return cand.resolve()  # the source tree, not colcon's symlinked build copy
    return None


def make_policies(checkpoint: str, roles: tuple[str, ...], profile: str = "dual_arm", seed: int = 0,
                  torch_threads: int = 1) -> dict[str, Any]:
    """{role: policy object} for `roles` (a subset of ROLES), created from the `checkpoint` parameter."""
    bad = [r for r in roles if r not in ROLES]
    if bad or not roles:
        raise PolicyLoadError(f"roles {roles} must be a non-empty subset of {ROLES}")
    spec = checkpoint.strip()
    if spec.startswith("python:"):
        try:
            _, module, func = spec.split(":", 2)
            factory = getattr(importlib.import_module(module), func)
        except (ValueError, ImportError, AttributeError) as e:
            raise PolicyLoadError(f"checkpoint {spec!r}: expected python:MODULE:FUNCTION importable here ({e})") from e
        made = factory(roles, profile, seed)
        missing = [r for r in roles if r not in made]
        if missing:
            raise PolicyLoadError(f"checkpoint {spec!r} returned no {missing}")
        return made
    try:
        import torch

        torch.set_num_threads(max(1, int(torch_threads)))
        from wayvla_core import policy
    except ImportError as e:
        raise PolicyLoadError(f"wayvla_core.policy cannot be imported ({e}); build the workspace (make setup)") from e
    if spec == "":
        path = default_checkpoint()
        spec = str(path) if path is not None else "tiny"
    if spec != "tiny" and not Path(spec).is_dir():
        raise PolicyLoadError(f"checkpoint {spec!r} is not a directory; give a checkpoint directory, 'tiny' or ''")
    return _load_real(policy, spec, roles, profile, seed)


def _load_real(policy: Any, spec: str, roles: tuple[str, ...], profile: str, seed: int) -> dict[str, Any]:
    """wayvla_core.policy objects; both roles at once share one model and its lock (co-located mode)."""
    def model() -> Any:
        return policy.random_init("tiny", profile, seed=seed) if spec == "tiny" else None

    out: dict[str, Any] = {}
    if "planner" in roles:
        m = model()
        out["planner"] = policy.Planner(m) if m is not None else policy.Planner.from_checkpoint(spec)
    if "executor" in roles:
        if "planner" in out:
            out["executor"] = policy.Executor.sharing(out["planner"], seed=seed)
        else:
            m = model()
            out["executor"] = policy.Executor(m, seed=seed) if m is not None \
                else policy.Executor.from_checkpoint(spec, seed=seed)
    return out
