"""Reading rosbag2 bags (MCAP or SQLite storage, CDR) with ``rosbags``: no ROS installation.

:class:`BagReader` opens a rosbag2 folder (``metadata.yaml`` + ``.mcap``/``.db3`` files), a
folder holding a single ``.mcap`` without ``metadata.yaml``, or a bare ``.mcap`` file, and
iterates the raw CDR messages of chosen topics in recorded order (log time; ties keep the
order in which they were written).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from graph_slam_backend.bags.bag_file import BagFile
from graph_slam_backend.bags.typestore import definition_types, jazzy_typestore, with_types

__all__ = ["BagReader", "RawMessage", "TopicInfo"]


class RawMessage(NamedTuple):
    """One recorded message: topic, type, log time (ns) and the CDR bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes | memoryview


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag.

    Attributes
    ----------
    name, msgtype
        Topic name and full message type (``pkg/msg/Name``).
    count
        Number of messages.
    qos
        Offered QoS profiles recorded with the topic (``rosbags.interfaces.Qos``).
    """

    name: str
    msgtype: str
    count: int
    qos: tuple[Any, ...] = field(default_factory=tuple)


def _resolve_bag_path(path: Path) -> Path:
    """Resolve the path rosbags' Reader should open (folder with metadata, or one storage file)."""
    if not path.exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    if path.is_dir() and not (path / "metadata.yaml").exists():
        files = sorted(path.glob("*.mcap"))
        if len(files) != 1:
            raise ValueError(
                f"{path} has no metadata.yaml and {len(files)} .mcap files (expected one)"
            )
        return files[0]
    return path


class BagReader(BagFile):
    """Read a rosbag2 bag (folder or bare ``.mcap``) with ``rosbags``.

    Use as a context manager::

        with BagReader(path) as bag:
            for msg in bag.messages(["odometry"]):
                ...

    Parameters
    ----------
    path
        rosbag2 folder, folder with one ``.mcap``, or an ``.mcap`` file.
    typestore
        ``rosbags`` typestore (default: Jazzy).  Message types of the bag that it does not
        know are registered from the definitions stored in the bag (into a private copy
        of the shared Jazzy store).
    """

    def __init__(self, path: str | Path, typestore: Any = None) -> None:
        from rosbags.rosbag2 import Reader

        self.path = Path(path)
        super().__init__(Reader(_resolve_bag_path(self.path)))
        self._typestore = typestore

    @property
    def typestore(self) -> Any:
        """The typestore used to deserialize (Jazzy plus the bag's own types)."""
        if self._typestore is None:
            self._typestore = jazzy_typestore()
        return self._typestore

    def _opened(self) -> None:
        """Register the bag's message types that the typestore does not know."""
        store = self.typestore
        missing: dict[str, Any] = {}
        for conn in self._handle.connections:
            if conn.msgtype in store.types or not conn.msgdef.data:
                continue
            missing.update(definition_types(conn.msgtype, conn.msgdef.data))
        self._typestore = with_types(store, missing)

    # -- metadata ---------------------------------------------------------------------
    def _check(self) -> None:
        """Raise ``RuntimeError`` unless the bag is open."""
        if not self._open:
            raise RuntimeError("BagReader is not open (use it as a context manager)")

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name."""
        self._check()
        out: dict[str, TopicInfo] = {}
        for conn in self._handle.connections:
            qos = tuple(getattr(conn.ext, "offered_qos_profiles", ()) or ())
            prev = out.get(conn.topic)
            count = conn.msgcount + (prev.count if prev else 0)
            out[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, qos or (
                prev.qos if prev else ()))
        return out

    @property
    def custom_data(self) -> dict[str, str]:
        """``metadata.yaml``'s ``custom_data`` (empty for a bare ``.mcap``)."""
        self._check()
        meta = getattr(self._handle.storage, "metadata", None)
        return dict(getattr(meta, "custom", None) or {})

    @property
    def start_time_ns(self) -> int:
        """Log time of the first message (ns)."""
        self._check()
        return int(self._handle.start_time)

    @property
    def end_time_ns(self) -> int:
        """Log time just after the last message (ns)."""
        self._check()
        return int(self._handle.end_time)

    @property
    def message_count(self) -> int:
        """Number of messages in the bag."""
        self._check()
        return int(self._handle.message_count)

    def count(self, topics: Iterable[str] | None = None) -> int:
        """Count the messages on ``topics`` (all topics if ``None``)."""
        infos = self.topics
        names = infos.keys() if topics is None else [t for t in topics if t in infos]
        return sum(infos[name].count for name in names)

    # -- messages ---------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Yield the raw messages of ``topics`` in recorded order.

        ``None`` means all topics; unknown names are ignored.
        """
        self._check()
        wanted = None if topics is None else set(topics)
        conns = [
            c for c in self._handle.connections if wanted is None or c.topic in wanted
        ]
        if not conns:
            return
        for conn, stamp, data in self._handle.messages(connections=conns):
            yield RawMessage(conn.topic, conn.msgtype, stamp, data)

    def deserialize(self, data: bytes | memoryview, msgtype: str) -> Any:
        """Deserialize CDR bytes into a ``rosbags`` message."""
        return self.typestore.deserialize_cdr(data, msgtype)

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """``(topic, log_time_ns, message)`` in recorded order, deserialized with rosbags."""
        store = self.typestore
        for msg in self.messages(topics):
            yield msg.topic, msg.log_time_ns, store.deserialize_cdr(msg.data, msg.msgtype)
