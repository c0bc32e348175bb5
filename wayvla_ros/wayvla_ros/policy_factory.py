"""The nodes' side of policy loading: the `checkpoint` parameter is a policy spec of
``wayvla_core.policy_spec`` ("" = the bundled default, a checkpoint directory, ``random:<config>[:mode]``,
``python:MODULE:FUNCTION``); both roles at once (co-located mode) share one model. A checkpoint that cannot be
loaded (missing, truncated, corrupted, or of another model) is a PolicyLoadError, a ParameterError: the node prints
what is wrong with which file and exits 2 (wayvla_ros.run)."""

from __future__ import annotations

import json
from typing import Any

from wayvla_core.policy_spec import ROLES, PolicySpecError, load_policies
from wayvla_ros.params import ParameterError


class PolicyLoadError(ParameterError):
    """The checkpoint parameter names nothing that can be loaded (the message says which file and why)."""


def resolve_cameras(policy: Any, cameras: list[str]) -> list[str]:
    """The cameras a node feeds its policy: its `cameras` parameter, which must name the cameras the policy reads
    (its model's, or a ``cameras`` attribute of a policy without one), in their order; empty = the policy's own (a
    checkpoint knows which cameras it was trained on)."""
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


def make_policies(checkpoint: str, roles: tuple[str, ...], profile: str = "dual_arm", seed: int = 0,
                  torch_threads: int = 1) -> dict[str, Any]:
    """{role: policy object} for `roles` (a subset of ROLES), created from the `checkpoint` parameter."""
    import torch

    from wayvla_core.checkpoint import CheckpointError

    torch.set_num_threads(max(1, int(torch_threads)))
    try:
        return load_policies(checkpoint, roles, profile, seed)
    except (PolicySpecError, CheckpointError, FileNotFoundError) as e:
        raise PolicyLoadError(f"parameter 'checkpoint': {e}") from None


__all__ = ["ROLES", "PolicyLoadError", "make_policies", "resolve_cameras"]
