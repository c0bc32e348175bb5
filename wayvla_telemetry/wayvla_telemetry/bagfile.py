"""Writing and opening rosbag2 bags, with errors that say what is wrong with a path.

A recorded bag is one directory with `metadata.yaml` and one storage file per split,
`<name>_<i>.mcap` (or `.db3`), the layout `ros2 bag record` produces. Each split is written by a
`rosbags` Writer into a scratch directory and moved into place when it is complete, and
`metadata.yaml` is rewritten after every split, so every closed split stays readable.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.interfaces import Connection, Qos
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer
from ruamel.yaml import YAML

CUSTOM_RAW = "wayvla.raw_topics"  # custom_data key: topics recorded without a usable definition
CUSTOM_SKIPPED = "wayvla.unrecordable_topics"  # custom_data key: topics that could not be subscribed


class BagError(RuntimeError):
    """A path is not a readable rosbag2 bag."""


@dataclass
class TopicSpec:
    topic: str
    msgtype: str
    msgdef: str  # '' when no definition was found: the messages are stored raw
    rihs01: str
    qos: list[Qos] = field(default_factory=list)


class SplitBagWriter:
    """Writes one bag directory, starting a new storage file when `split()` is called."""

    def __init__(self, path: Path, storage: str = "mcap") -> None:
        if path.exists():
            raise BagError(f"output '{path}' exists already; choose a new directory (bags are never overwritten)")
        self.path = path
        self.plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
        self.ext = {"mcap": ".mcap", "sqlite3": ".db3"}[storage]
        self.specs: dict[str, TopicSpec] = {}
        self.custom: dict[str, str] = {}
        self.parts: list[dict] = []  # metadata of closed splits
        self.part_bytes = 0
        self.part_start_ns: int | None = None
        self.total_messages = 0
        self._writer: Writer | None = None
        self._conns: dict[str, Connection] = {}
        path.mkdir(parents=True)

    def _part_dir(self, i: int) -> Path:
        return self.path / f"{self.path.name}_{i}"

    def _open_part(self) -> None:
        self._writer = Writer(self._part_dir(len(self.parts)), version=9, storage_plugin=self.plugin)
        self._writer.open()
        self._conns = {}
        self.part_bytes, self.part_start_ns = 0, None
        for spec in self.specs.values():
            self._add(spec)

    def _add(self, spec: TopicSpec) -> None:
        assert self._writer is not None
        self._conns[spec.topic] = self._writer.add_connection(
            spec.topic, spec.msgtype, msgdef=spec.msgdef, rihs01=spec.rihs01 or "RIHS01_" + "0" * 64,
            offered_qos_profiles=spec.qos)

    def add_topic(self, spec: TopicSpec) -> None:
        self.specs[spec.topic] = spec
        if self._writer is not None:
            self._add(spec)

    def write(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        if self._writer is None:
            self._open_part()
        assert self._writer is not None
        self._writer.write(self._conns[topic], t_ns, data)
        self.part_bytes += len(data)
        self.part_start_ns = t_ns if self.part_start_ns is None else min(self.part_start_ns, t_ns)
        self.total_messages += 1

    def split(self) -> None:
        """Close the current storage file (if any); the next write opens a new one."""
        if self._writer is None:
            return
        w, self._writer = self._writer, None
        for k, v in self.custom.items():
            w.set_custom_data(k, v)
        w.close()
        part = self._part_dir(len(self.parts))
        meta = YAML(typ="safe").load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        for f in meta["relative_file_paths"]:
            shutil.move(str(part / f), str(self.path / f))
        shutil.rmtree(part)
        self.parts.append(meta)
        self._write_metadata()

    def close(self) -> None:
        if self._writer is None and not self.parts:  # nothing was written: an empty but valid bag
            self._open_part()
        self.split()

    def _write_metadata(self) -> None:
        parts = self.parts
        start = min(p["starting_time"]["nanoseconds_since_epoch"] for p in parts if p["message_count"]) \
            if any(p["message_count"] for p in parts) else parts[0]["starting_time"]["nanoseconds_since_epoch"]
        end = max((p["starting_time"]["nanoseconds_since_epoch"] + p["duration"]["nanoseconds"]
                   for p in parts if p["message_count"]), default=start)
        topics: dict[tuple[str, str], dict] = {}
        for p in parts:
            for t in p["topics_with_message_count"]:
                key = (t["topic_metadata"]["name"], t["topic_metadata"]["type"])
                if key in topics:
                    topics[key]["message_count"] += t["message_count"]
                else:
                    topics[key] = {"topic_metadata": t["topic_metadata"], "message_count": t["message_count"]}
        meta = dict(parts[-1])
        meta.update({
            "relative_file_paths": [f for p in parts for f in p["relative_file_paths"]],
            "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(p["message_count"] for p in parts),
            "topics_with_message_count": list(topics.values()),
            "files": [f for p in parts for f in p["files"]],
            "custom_data": dict(self.custom) or None,
        })
        tmp = self.path / "metadata.yaml.tmp"
        with tmp.open("w") as fh:
            YAML(typ="safe").dump({"rosbag2_bagfile_information": meta}, fh)
        tmp.replace(self.path / "metadata.yaml")


def open_bag(path: str | Path) -> Reader:
    """An opened rosbags Reader, or a BagError that says why `path` is not a usable bag."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: no such file or directory")
    if p.is_file():
        hint = " (pass the bag's directory, not its storage file)" if p.suffix in (".mcap", ".db3") else ""
        raise BagError(f"{p}: is a file, not a rosbag2 bag directory{hint}")
    if not (p / "metadata.yaml").exists():
        stores = sorted(str(x.relative_to(p)) for x in [*p.glob("*"), *p.glob(f"{p.name}_*/*")]
                        if x.suffix in (".mcap", ".db3"))
        if stores:
            raise BagError(f"{p}: truncated bag: storage files {stores} but no metadata.yaml (the recorder was "
                           "killed before it could close the bag; only a clean SIGINT/SIGTERM stop finishes it)")
        raise BagError(f"{p}: not a rosbag2 bag (no metadata.yaml in this directory)")
    reader = Reader(p)
    try:
        reader.open()
    except (ReaderError, FileNotFoundError, OSError, KeyError, ValueError) as e:
        raise BagError(f"{p}: unreadable or truncated bag: {e}") from e
    except Exception as e:  # noqa: BLE001 - the storage plugins raise assorted errors on cut files
        raise BagError(f"{p}: unreadable or truncated bag: {type(e).__name__}: {e}") from e
    return reader


def iter_messages(reader: Reader, topics: Sequence[str] | None = None) -> Iterator[tuple[Connection, int, bytes]]:
    """Messages in time order; a storage file cut short raises BagError instead of a storage-level error."""
    conns = [c for c in reader.connections if topics is None or c.topic in topics]
    if topics is not None and not conns:
        return
    try:
        yield from reader.messages(connections=conns)
    except BagError:
        raise
    except Exception as e:  # noqa: BLE001
        raise BagError(f"{reader.path}: truncated or corrupt bag while reading messages: {type(e).__name__}: {e}") \
            from e


def custom_list(path: str | Path, key: str) -> list[dict]:
    """A JSON list the recorder stored in the bag's metadata custom_data ([] when absent)."""
    try:
        meta = YAML(typ="safe").load((Path(path) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return json.loads((meta.get("custom_data") or {}).get(key, "[]"))
    except (OSError, KeyError, TypeError, ValueError):
        return []
