"""Reading rosbag2 bags (MCAP or SQLite storage, CDR) with ``rosbags``: no ROS installation.

:class:`BagReader` opens a rosbag2 folder (``metadata.yaml`` + ``.mcap``/``.db3`` files), a
folder holding a single ``.mcap`` without ``metadata.yaml``, or a bare ``.mcap`` file, and
iterates the raw CDR messages of chosen topics in recorded order (log time; ties keep the
order in which they were written).  A damaged bag is read as far as it is readable
(:mod:`~graph_slam_backend.bags.bag_io.bag_open`: a missing or damaged ``metadata.yaml``, an MCAP
file cut short or with a damaged record); :attr:`BagReader.warnings` and
:attr:`BagReader.damage` say how, and the warnings are logged when the bag opens.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from graph_slam_backend.bags.bag_io.bag_file import BagFile
from graph_slam_backend.bags.bag_io.bag_open import mcap_file_of, open_bag_handle, salvage_mcap
from graph_slam_backend.bags.bag_io.mcap_salvage import SalvagedMcap, SalvageReport
from graph_slam_backend.bags.bag_io.typestore import definition_types, jazzy_typestore, with_types

__all__ = ["BagReader", "RawMessage", "TopicInfo"]

LOG = logging.getLogger("graph_slam_backend.bags.bag_reader")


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

    Attributes
    ----------
    warnings
        How a damaged bag was read (set when it opens; empty for an intact bag).
    damage
        What of a damaged ``.mcap`` was read and what was lost, or ``None``.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    """

    def __init__(self, path: str | Path, typestore: Any = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"bag {self.path} does not exist")
        super().__init__(None)
        self._typestore = typestore
        self._unregistered = False  # the bag's own types wait for the typestore's first use
        self.warnings: list[str] = []
        self.damage: SalvageReport | None = None

    def _open_handle(self) -> None:
        """Open the bag, with the fallbacks of :func:`~.bag_open.open_bag_handle`."""
        opened = open_bag_handle(self.path)
        self._handle, self.warnings, self.damage = opened.handle, opened.warnings, opened.damage
        for warning in self.warnings:
            LOG.warning("%s", warning)

    @property
    def typestore(self) -> Any:
        """The typestore used to deserialize (Jazzy plus the bag's own types).

        Made at its first use (Jazzy's store takes a while to build): a replay whose inputs
        all decode without it never builds it (:attr:`lazy_typestore`).
        """
        if self._typestore is None:
            self._typestore = jazzy_typestore()
        if self._unregistered:
            self._unregistered = False
            store = self._typestore
            missing: dict[str, Any] = {}
            for conn in self._handle.connections:
                if conn.msgtype in store.types or not conn.msgdef.data:
                    continue
                missing.update(definition_types(conn.msgtype, conn.msgdef.data))
            self._typestore = with_types(store, missing)
        return self._typestore

    @property
    def lazy_typestore(self) -> Any:
        """:attr:`typestore`, built only when an attribute of it is first read."""
        return _LazyTypestore(self)

    def _opened(self) -> None:
        """Register the bag's message types that the typestore does not know (at its first use)."""
        self._unregistered = True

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
        """``metadata.yaml``'s ``custom_data`` (empty for a bare ``.mcap``).

        A damaged ``.mcap`` has that of its ``rosbag2`` metadata record if it was read, else
        that of the folder's ``metadata.yaml`` if it parses.
        """
        self._check()
        if isinstance(self._handle, SalvagedMcap):
            return dict(self._handle.custom_data)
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

        ``None`` means all topics; unknown names are ignored.  A damaged chunk found on the
        way (an MCAP file whose index reads, a chunk that does not: checksum, size) ends
        the bag there, with a warning: the reader goes on with the readable part
        (:class:`~.mcap_salvage.SalvagedMcap`) after the messages already given.
        """
        from rosbags.rosbag2 import ReaderError

        self._check()
        wanted = None if topics is None else set(topics)
        conns = self._wanted(wanted)
        if not conns:  # (rosbags reads every topic for no connection)
            return
        given, digest = 0, 0
        try:
            for conn, stamp, data in self._handle.messages(connections=conns):
                yield RawMessage(conn.topic, conn.msgtype, stamp, data)
                given, digest = given + 1, hash((digest, conn.topic, stamp))
        except ReaderError as exc:
            file = mcap_file_of(self._handle)
            if file is None:
                raise
            self._switch_to_salvage(file, exc)
            yield from self._messages_after(wanted, given, digest, exc)

    def _wanted(self, wanted: set[str] | None) -> list[Any]:
        """Return the connections of the ``wanted`` topics (``None``: all)."""
        return [c for c in self._handle.connections if wanted is None or c.topic in wanted]

    def _switch_to_salvage(self, file: Path, error: Exception) -> None:
        """Go on with the readable part of ``file`` after ``error`` (logged as a warning)."""
        opened = salvage_mcap(file, [], error, self.custom_data)
        self._handle.close()
        self._handle, self.damage = opened.handle, opened.damage
        self.warnings.extend(opened.warnings)
        for warning in opened.warnings:
            LOG.warning("%s", warning)

    def _messages_after(self, wanted: set[str] | None, given: int, digest: int,
                        error: Exception) -> Iterator[RawMessage]:
        """Yield the salvaged messages after the first ``given`` (those already given).

        Raises ``error`` if the salvaged order does not start with the messages given
        (``digest`` of their topics and log times): the reader cannot go on then.
        """
        check, seen = 0, 0
        conns = self._wanted(wanted)
        for conn, stamp, data in self._handle.messages(connections=conns) if conns else ():
            if seen == given and check != digest:
                raise error
            if seen >= given:
                yield RawMessage(conn.topic, conn.msgtype, stamp, data)
            else:
                check = hash((check, conn.topic, stamp))
            seen += 1
        if seen <= given and check != digest:
            raise error

    def deserialize(self, data: bytes | memoryview, msgtype: str) -> Any:
        """Deserialize CDR bytes into a ``rosbags`` message."""
        return self.typestore.deserialize_cdr(data, msgtype)

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """``(topic, log_time_ns, message)`` in recorded order, deserialized with rosbags."""
        store = self.typestore
        for msg in self.messages(topics):
            yield msg.topic, msg.log_time_ns, store.deserialize_cdr(msg.data, msg.msgtype)


class _LazyTypestore:
    """Stands for a reader's :attr:`BagReader.typestore` until one of its attributes is read."""

    def __init__(self, reader: BagReader) -> None:
        self._reader = reader

    def __getattr__(self, name: str) -> Any:
        return getattr(self._reader.typestore, name)
