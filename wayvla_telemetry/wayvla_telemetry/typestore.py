"""Message definitions for bags: a rosbags typestore that knows ROS 2 Jazzy's types, ours, and any
installed package's, plus the Python message classes rclpy needs to subscribe.

Definitions come from the `.msg` files a package installs under `share/<pkg>/msg/` (found through
the ament index), so a bag carries the exact text any rosbags reader needs to decode it.
"""

from __future__ import annotations

import importlib
import os
import re
from collections.abc import Sequence
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

OUR_PACKAGES = ("wayvla_msgs",)
_UNKNOWN_RE = re.compile(r"Type '([^']+)' is unknown")
_TYPE_RE = re.compile(r"^([A-Za-z_][\w]*)/msg/([A-Za-z_][\w]*)$")


class DefinitionError(LookupError):
    """No message definition can be found for a type."""


def split_type(msgtype: str) -> tuple[str, str]:
    """'sensor_msgs/msg/JointState' -> ('sensor_msgs', 'JointState'); raise ValueError on other shapes."""
    m = _TYPE_RE.match(msgtype)
    if not m:
        raise ValueError(f"'{msgtype}' is not a message type of the form <package>/msg/<Name>")
    return m.group(1), m.group(2)


def import_msg_class(msgtype: str) -> type:
    """The rclpy message class for a type string, imported from `<pkg>.msg`."""
    pkg, name = split_type(msgtype)
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError) as e:
        raise ImportError(f"message type '{msgtype}' is not importable here ({e}); is its package built and "
                          "sourced?") from e


def package_msg_dir(pkg: str) -> Path | None:
    """share/<pkg>/msg through the ament index; without a ROS environment, our own packages' source tree."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return _workspace_msg_dir(pkg)
    if not os.environ.get("AMENT_PREFIX_PATH"):
        return _workspace_msg_dir(pkg)
    try:
        d = Path(get_package_share_directory(pkg)) / "msg"
    except PackageNotFoundError:
        return None
    return d if d.is_dir() else None


def _workspace_msg_dir(pkg: str) -> Path | None:
    d = Path(__file__).resolve().parents[2] / pkg / "msg"
    return d if d.is_dir() else None


class Types:
    """A typestore that grows on demand: `ensure(msgtype)` registers a type and its dependencies."""

    def __init__(self, preload: Sequence[str] = OUR_PACKAGES) -> None:
        self.store: Typestore = get_typestore(Stores.ROS2_JAZZY)
        self._loaded: set[str] = set()
        for pkg in preload:
            try:
                self._load_package(pkg)
            except DefinitionError:
                pass  # not built here; types of that package are then decodable only from a bag's own msgdefs

    def _load_package(self, pkg: str) -> None:
        if pkg in self._loaded:
            return
        d = package_msg_dir(pkg)
        if d is None:
            raise DefinitionError(f"package '{pkg}' has no installed msg/ directory")
        typs = {}
        for f in sorted(d.glob("*.msg")):
            typs.update(get_types_from_msg(f.read_text(), f"{pkg}/msg/{f.stem}"))
        self.store.register(typs)
        self._loaded.add(pkg)

    def ensure(self, msgtype: str) -> None:
        """Make `msgtype` (and every type it uses) known; raise DefinitionError if impossible."""
        for _ in range(32):  # each round loads the package of one missing dependency
            try:
                self.store.generate_msgdef(msgtype, ros_version=2)
                return
            except Exception as e:  # noqa: BLE001 - rosbags raises assorted errors for broken definitions
                m = _UNKNOWN_RE.search(str(e))
                if not m:
                    raise DefinitionError(f"definition of '{msgtype}' is unusable: {e}") from e
                missing = m.group(1)
            try:
                pkg, _ = split_type(missing)
            except ValueError as e:
                raise DefinitionError(f"definition of '{msgtype}' needs unknown type '{missing}'") from e
            if pkg in self._loaded:
                raise DefinitionError(f"type '{missing}' is not defined by package '{pkg}'")
            try:
                self._load_package(pkg)
            except Exception as e:  # noqa: BLE001
                raise DefinitionError(f"no definition for '{missing}': {e}") from e
        raise DefinitionError(f"definition of '{msgtype}' has too many unresolved dependencies")

    def definition(self, msgtype: str) -> tuple[str, str]:
        """(msgdef text, RIHS01 hash) for a bag connection."""
        self.ensure(msgtype)
        return self.store.generate_msgdef(msgtype, ros_version=2)[0], self.store.hash_rihs01(msgtype)

    def deserialize(self, data: bytes | memoryview, msgtype: str) -> object:
        self.ensure(msgtype)
        return self.store.deserialize_cdr(data, msgtype)

    def register_from_bag(self, msgtype: str, msgdef: str) -> None:
        """Register a type from the definition text stored in a bag (rosbags' msg format with deps)."""
        from rosbags.typesys import get_types_from_msg as parse
        if msgtype in self.store.fielddefs or not msgdef:
            return
        typs: dict = {}
        # A stored definition is the type's own text followed by '====' separated 'MSG: pkg/Name' sections.
        parts = re.split(r"^=+\s*$", msgdef, flags=re.M)
        typs.update(parse(parts[0], msgtype))
        for part in parts[1:]:
            head, _, body = part.strip().partition("\n")
            if head.startswith("MSG: "):
                name = head[5:].strip()
                if "/msg/" not in name:
                    name = name.replace("/", "/msg/", 1)
                if name not in self.store.fielddefs:
                    typs.update(parse(body, name))
        self.store.register(typs)
