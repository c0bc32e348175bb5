"""Typed, documented, range-checked ROS parameters.

Each node lists its parameters as `Param`s; `declare_params` declares them with a
type, a description and (for numbers) a range, so `--ros-args -p` and
`--params-file` values are checked by rclpy itself, and a bad value ends the node
with a message that names the parameter.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.node import Node

_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
    list: ParameterType.PARAMETER_STRING_ARRAY,
}


def _camera_names() -> tuple[str, ...]:
    from wayvla_core.profiles import get_profile, profile_names

    return tuple(dict.fromkeys(c for n in profile_names() for c in get_profile(n).camera_names))


def _cameras_ok(v: list[str]) -> str | None:
    names = _camera_names()
    bad = [c for c in v if c not in names]
    return f"unknown cameras {bad}; choose from {list(names)} (or none: the checkpoint's own)" if bad else None


def policy_params(role: str) -> list[Param]:
    """The parameters every node that runs a policy declares (planner, executor, co-located runner)."""
    from wayvla_core.policy_spec import GRAMMAR
    from wayvla_core.profiles import profile_names

    return [
        Param("checkpoint", "", f"the policy: {GRAMMAR}"),
        Param("profile", "dual_arm", "robot profile", choices=tuple(profile_names())),
        Param("cameras", [], f"camera names fed to the {role}, in order; empty = the checkpoint's own",
              check=_cameras_ok),
        Param("seed", 0, "seed of a random-init model and of the sampled delays", min=0),
        Param("torch_threads", 1, f"torch CPU threads for the {role}", min=1, max=64),
    ]


class ParameterError(ValueError):
    """A parameter has a value the node cannot run with."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] = ()
    check: Callable[[Any], str | None] | None = field(default=None, compare=False)  # returns an error text

    @property
    def kind(self) -> type:
        return type(self.default)


def _descriptor(p: Param) -> ParameterDescriptor:
    d = ParameterDescriptor(name=p.name, type=_TYPES[p.kind], description=p.description)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    if p.kind is int and (p.min is not None or p.max is not None):
        d.integer_range = [IntegerRange(from_value=int(p.min if p.min is not None else -(2**62)),
                                        to_value=int(p.max if p.max is not None else 2**62), step=0)]
    if p.kind is float and (p.min is not None or p.max is not None):
        d.floating_point_range = [FloatingPointRange(from_value=float(p.min if p.min is not None else -1e300),
                                                     to_value=float(p.max if p.max is not None else 1e300), step=0.0)]
    return d


def declare_params(node: Node, params: list[Param]) -> dict[str, Any]:
    """Declare `params` on `node` and return their values; raise ParameterError on a bad one."""
    values: dict[str, Any] = {}
    for p in params:
        try:
            value = node.declare_parameter(p.name, p.default, _descriptor(p)).value
        except (InvalidParameterTypeException, InvalidParameterValueException, ParameterException) as e:
            raise ParameterError(f"parameter '{p.name}': {e} ({p.description})") from e
        if p.kind is float and isinstance(value, int):
            value = float(value)
        if p.choices and value not in p.choices:
            raise ParameterError(f"parameter '{p.name}' is {value!r}; it must be one of {', '.join(p.choices)}")
        for bound, ok in ((p.min, lambda v, b: v >= b), (p.max, lambda v, b: v <= b)):
            if bound is not None and isinstance(value, (int, float)) and not ok(value, bound):
                raise ParameterError(f"parameter '{p.name}' is {value}; it must lie in [{p.min}, {p.max}]")
        if p.check is not None and (err := p.check(value)):
            raise ParameterError(f"parameter '{p.name}' is {value!r}: {err}")
        values[p.name] = value
    return values
