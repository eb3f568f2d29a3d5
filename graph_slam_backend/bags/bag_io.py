"""rosbag2 bags (MCAP storage, CDR) read and written with ``rosbags``: no ROS installation.

Reading
-------
:class:`BagReader` opens a rosbag2 folder (``metadata.yaml`` + ``.mcap``/``.db3`` files), a
folder holding a single ``.mcap`` without ``metadata.yaml``, or a bare ``.mcap`` file, and
iterates the raw CDR messages of chosen topics in recorded order (log time; ties keep the
order in which they were written).

Writing
-------
:class:`BagWriter` writes a rosbag2 folder ``OUT/`` with ``OUT/OUT.mcap`` and a
``metadata.yaml`` of the shape rosbag2 Jazzy's reader requires: ``version: 9``,
``storage_identifier: mcap``, per topic ``serialization_format: cdr``, the
``type_description_hash`` (RIHS01) and ``offered_qos_profiles`` as a YAML sequence with
string enums (``keep_last``, ``reliable``, ``transient_local``...; the v9 form), plus
``relative_file_paths``, ``files``, ``custom_data`` and ``ros_distro``.  The MCAP file uses the
``ros2`` profile: ``ros2msg`` schemas, ``cdr`` channels whose metadata carries
``offered_qos_profiles`` (as ``ros2 bag record`` writes them).

Fast codecs
-----------
``typestore.deserialize_cdr`` costs ~15 us per ``PoseWithCovarianceStamped``, more than the
rest of an offline replay step.  :func:`decode_pose_with_covariance` reads the fields the
back-end needs straight from the CDR bytes (~1-2 us), and :func:`encode_path` serializes a
``nav_msgs/Path`` with numpy, byte-identical to ``serialize_cdr(make_path(...))`` (tests check
both against rosbags).  Anything that is not little-endian plain CDR falls back to rosbags.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "DEFAULT_QOS",
    "LATCHED_QOS",
    "BagReader",
    "BagWriter",
    "RawMessage",
    "TopicInfo",
    "decode_pose_with_covariance",
    "encode_path",
    "jazzy_typestore",
    "make_qos",
    "qos_to_dict",
]

#: Type names the fast decoder understands (the pose part of both).
POSE_WITH_COVARIANCE_TYPES = (
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
)

_CDR_LE = b"\x00\x01"
# rmw's RMW_DURATION_INFINITE {9223372036 s, 854775807 ns}, what rosbag2 Jazzy records.
_INFINITE = (9223372036, 854775807)
_TYPESTORE: Any = None


def jazzy_typestore() -> Any:
    """The shared ``rosbags`` typestore of ROS 2 Jazzy (created on first use)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


# ------------------------------------------------------------------------------------ QoS
def make_qos(
    reliability: str = "reliable",
    durability: str = "volatile",
    depth: int = 10,
    history: str = "keep_last",
) -> Any:
    """A ``rosbags.interfaces.Qos`` with unspecified (infinite) deadline/lifespan/lease.

    Parameters
    ----------
    reliability
        ``'reliable'`` or ``'best_effort'``.
    durability
        ``'volatile'`` or ``'transient_local'``.
    depth
        History depth.
    history
        ``'keep_last'`` or ``'keep_all'``.
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    inf = QosTime(*_INFINITE)
    return Qos(
        QosHistory[history.upper()],
        int(depth),
        QosReliability[reliability.upper()],
        QosDurability[durability.upper()],
        inf,
        inf,
        QosLiveliness.AUTOMATIC,
        inf,
        False,
    )


#: Reliable, volatile, keep last 10: what a usual publisher offers.
DEFAULT_QOS = make_qos()
#: Reliable, transient local, keep last 1: a latched topic (e.g. ``optimized_path``).
LATCHED_QOS = make_qos(durability="transient_local", depth=1)


def qos_to_dict(qos: Any) -> dict[str, Any]:
    """A QoS profile as plain values (the v9 ``metadata.yaml`` spelling)."""
    return {
        "history": qos.history.name.lower(),
        "depth": int(qos.depth),
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "deadline": {"sec": qos.deadline.sec, "nsec": qos.deadline.nsec},
        "lifespan": {"sec": qos.lifespan.sec, "nsec": qos.lifespan.nsec},
        "liveliness": qos.liveliness.name.lower(),
        "liveliness_lease_duration": {
            "sec": qos.liveliness_lease_duration.sec,
            "nsec": qos.liveliness_lease_duration.nsec,
        },
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


# --------------------------------------------------------------------------------- reading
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
    """The path rosbags' Reader should open (folder with metadata, or one storage file)."""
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


class BagReader:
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
        know are registered from the definitions stored in the bag.
    """

    def __init__(self, path: str | Path, typestore: Any = None) -> None:
        from rosbags.rosbag2 import Reader

        self.path = Path(path)
        self._reader = Reader(_resolve_bag_path(self.path))
        self._typestore = typestore
        self._open = False

    # -- lifetime -------------------------------------------------------------------
    def open(self) -> BagReader:
        """Open the bag (also done by ``with``)."""
        if not self._open:
            self._reader.open()
            self._open = True
            self._register_unknown_types()
        return self

    def close(self) -> None:
        """Close the bag."""
        if self._open:
            self._reader.close()
            self._open = False

    def __enter__(self) -> BagReader:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def typestore(self) -> Any:
        """The typestore used to deserialize (Jazzy plus the bag's own types)."""
        if self._typestore is None:
            self._typestore = jazzy_typestore()
        return self._typestore

    def _register_unknown_types(self) -> None:
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        store = self.typestore
        missing: dict[str, Any] = {}
        for conn in self._reader.connections:
            if conn.msgtype in store.types or not conn.msgdef.data:
                continue
            text = conn.msgdef.data
            if text.startswith("=" * 80 + "\nIDL: "):
                for part in text.split("=" * 80 + "\n")[1:]:
                    missing.update(get_types_from_idl(part.split("\n", 1)[1]))
                continue
            # ros2msg: the main definition, then "=====\nMSG: pkg/Name\n..." sections.
            sections = text.split("=" * 80 + "\n")
            missing.update(get_types_from_msg(sections[0], conn.msgtype))
            for section in sections[1:]:
                header, _, body = section.partition("\n")
                name = header.removeprefix("MSG: ").strip()
                if "/msg/" not in name:
                    name = name.replace("/", "/msg/", 1)
                missing.update(get_types_from_msg(body, name))
        if missing:
            if store is _TYPESTORE:  # never extend the shared store: use a private one
                from rosbags.typesys import Stores, get_typestore

                store = get_typestore(Stores.ROS2_JAZZY)
                self._typestore = store
            store.register({k: v for k, v in missing.items() if k not in store.types})

    # -- metadata ---------------------------------------------------------------------
    def _check(self) -> None:
        if not self._open:
            raise RuntimeError("BagReader is not open (use it as a context manager)")

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name."""
        self._check()
        out: dict[str, TopicInfo] = {}
        for conn in self._reader.connections:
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
        meta = getattr(self._reader.storage, "metadata", None)
        return dict(getattr(meta, "custom", None) or {})

    @property
    def start_time_ns(self) -> int:
        """Log time of the first message (ns)."""
        self._check()
        return int(self._reader.start_time)

    @property
    def end_time_ns(self) -> int:
        """Log time just after the last message (ns)."""
        self._check()
        return int(self._reader.end_time)

    @property
    def message_count(self) -> int:
        """Number of messages in the bag."""
        self._check()
        return int(self._reader.message_count)

    def count(self, topics: Iterable[str] | None = None) -> int:
        """Number of messages on ``topics`` (all topics if ``None``)."""
        infos = self.topics
        names = infos.keys() if topics is None else [t for t in topics if t in infos]
        return sum(infos[name].count for name in names)

    # -- messages ---------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Raw messages of ``topics`` (all if ``None``; unknown names are ignored), in
        recorded order."""
        self._check()
        wanted = None if topics is None else set(topics)
        conns = [
            c for c in self._reader.connections if wanted is None or c.topic in wanted
        ]
        if not conns:
            return
        for conn, stamp, data in self._reader.messages(connections=conns):
            yield RawMessage(conn.topic, conn.msgtype, stamp, data)

    def deserialize(self, data: bytes | memoryview, msgtype: str) -> Any:
        """Deserialize CDR bytes into a ``rosbags`` message."""
        return self.typestore.deserialize_cdr(data, msgtype)

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """``(topic, log_time_ns, message)`` in recorded order, deserialized with rosbags."""
        store = self.typestore
        for msg in self.messages(topics):
            yield msg.topic, msg.log_time_ns, store.deserialize_cdr(msg.data, msg.msgtype)


# --------------------------------------------------------------------------------- writing
class BagWriter:
    """Write a rosbag2 (version 9, MCAP) bag folder.

    Parameters
    ----------
    path
        Folder to create (must not exist); holds ``metadata.yaml`` and ``<name>.mcap``.
    typestore
        ``rosbags`` typestore for serialization and message definitions (default: Jazzy).
    custom_data
        String key/values for ``metadata.yaml``'s ``custom_data``.
    """

    def __init__(
        self,
        path: str | Path,
        typestore: Any = None,
        custom_data: Mapping[str, str] | None = None,
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        self.typestore = typestore or jazzy_typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._custom = dict(custom_data or {})
        self._connections: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self._open = False
        self.counts: dict[str, int] = {}

    def open(self) -> BagWriter:
        """Create the folder and the storage file (also done by ``with``)."""
        if not self._open:
            self._writer.open()
            self._open = True
            self._custom.setdefault("writer", "graph_slam_backend.bags.bag_io")
            for key, value in self._custom.items():
                self._writer.set_custom_data(str(key), str(value))
        return self

    def close(self) -> None:
        """Finish the MCAP file (index, summary) and write ``metadata.yaml``."""
        if self._open:
            self._writer.close()
            self._open = False

    def abort(self) -> None:
        """Stop without writing the index or ``metadata.yaml``."""
        if self._open:
            self._writer.abort()
            self._open = False

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def add_topic(
        self, name: str, msgtype: str, qos: Any | Sequence[Any] | None = None
    ) -> None:
        """Register a topic.

        Parameters
        ----------
        name
            Topic name.
        msgtype
            Full type name, e.g. ``'nav_msgs/msg/Path'``.
        qos
            One ``Qos`` or a sequence of them (the offered profiles); default
            :data:`DEFAULT_QOS` (reliable, volatile, keep last 10).
        """
        if not self._open:
            self.open()
        if name in self._connections:
            raise ValueError(f"topic {name!r} was already added")
        if qos is None:
            profiles = [DEFAULT_QOS]
        elif hasattr(qos, "reliability"):
            profiles = [qos]
        else:
            profiles = list(qos)
        self._connections[name] = self._writer.add_connection(
            name, msgtype, typestore=self.typestore, offered_qos_profiles=profiles
        )
        self._types[name] = msgtype
        self.counts[name] = 0

    def has_topic(self, name: str) -> bool:
        """Whether ``name`` was added."""
        return name in self._connections

    def write_raw(self, topic: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Write serialized CDR bytes with the given log (record) time."""
        self._writer.write(self._connections[topic], int(log_time_ns), data)
        self.counts[topic] += 1

    def write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        """Serialize a ``rosbags`` message with the typestore and write it."""
        data = self.typestore.serialize_cdr(msg, self._types[topic])
        self.write_raw(topic, log_time_ns, data)


# ------------------------------------------------------------------------------ fast codecs
_SEC_NSEC_LEN = struct.Struct("<iII")
_U32 = struct.Struct("<I")
_POSE_COV = struct.Struct("<43d")


def decode_pose_with_covariance(
    data: bytes | memoryview, msgtype: str, typestore: Any = None
) -> tuple[int, str, str | None, np.ndarray, np.ndarray]:
    """The pose part of a ``PoseWithCovarianceStamped`` or ``nav_msgs/Odometry`` message.

    Reads little-endian plain CDR directly (header stamp and frame, the child frame of an
    ``Odometry``, the 7 pose values and the 36 covariance values); other encodings go
    through ``typestore.deserialize_cdr``.

    Returns
    -------
    stamp_ns : int
    frame_id : str
    child_frame_id : str or None
        ``None`` for ``PoseWithCovarianceStamped``.
    pose7 : numpy.ndarray
        ``(7,)`` ``x, y, z, qx, qy, qz, qw`` as recorded (not normalized).
    cov36 : numpy.ndarray
        ``(36,)`` row-major ROS covariance.
    """
    buf = data if isinstance(data, bytes) else bytes(data)
    if buf[:2] != _CDR_LE or msgtype not in POSE_WITH_COVARIANCE_TYPES:
        return _decode_slow(buf, msgtype, typestore)
    try:
        sec, nanosec, length = _SEC_NSEC_LEN.unpack_from(buf, 4)
        off = 12 + length  # relative to the end of the 4-byte encapsulation header
        frame = buf[16:16 + length - 1].decode()
        child = None
        if msgtype == "nav_msgs/msg/Odometry":
            off = (off + 3) & ~3
            (clen,) = _U32.unpack_from(buf, 4 + off)
            child = buf[8 + off:8 + off + clen - 1].decode()
            off += 4 + clen
        off = (off + 7) & ~7
        values = np.frombuffer(buf, dtype="<f8", count=43, offset=4 + off)
    except (struct.error, ValueError, UnicodeDecodeError):
        return _decode_slow(buf, msgtype, typestore)
    return sec * 1_000_000_000 + nanosec, frame, child, values[:7], values[7:]


def _decode_slow(
    buf: bytes, msgtype: str, typestore: Any
) -> tuple[int, str, str | None, np.ndarray, np.ndarray]:
    store = typestore or jazzy_typestore()
    msg = store.deserialize_cdr(buf, msgtype)
    stamp = msg.header.stamp
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    pose7 = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=float)
    cov = np.asarray(msg.pose.covariance, dtype=float).reshape(-1)
    child = getattr(msg, "child_frame_id", None)
    return stamp.sec * 1_000_000_000 + stamp.nanosec, msg.header.frame_id, child, pose7, cov


def _cdr_string(text: str) -> bytes:
    raw = text.encode() + b"\x00"
    return _U32.pack(len(raw)) + raw


def encode_path(stamp_ns: int, frame_id: str, stamps_ns: np.ndarray, poses7: np.ndarray) -> bytes:
    """Serialize a ``nav_msgs/Path`` (every pose in ``frame_id``) to little-endian CDR.

    Byte-identical to ``typestore.serialize_cdr(make_path(RosbagsTypes(), ...))`` (with zero
    padding), built with numpy in O(N) vector operations.

    Parameters
    ----------
    stamp_ns
        Stamp of the path header (ns).
    frame_id
        Frame of the path and of every pose.
    stamps_ns
        ``(N,)`` integer stamps of the poses.
    poses7
        ``(N, 7)`` poses ``x, y, z, qx, qy, qz, qw``.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    poses = np.ascontiguousarray(poses7, dtype="<f8")
    n = stamps.shape[0]
    if poses.shape != (n, 7):
        raise ValueError(f"expected stamps (N,) and poses (N, 7), got {stamps.shape} {poses.shape}")
    secs, nsecs = np.divmod(stamps, 1_000_000_000)
    if n and (secs.min() < -(2**31) or secs.max() > 2**31 - 1):
        raise ValueError("a pose stamp is outside the int32 seconds range")
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    frame = frame_id.encode() + b"\x00"
    body = bytearray(struct.pack("<iI", sec, nsec) + _cdr_string(frame_id))
    body += b"\x00" * ((-len(body)) % 4)
    body += _U32.pack(n)
    if n == 0:
        return b"\x00\x01\x00\x00" + bytes(body)
    # Element layout (start 4-aligned): sec, nanosec, len, frame bytes, pad to 8, 7 doubles.
    head = 12 + len(frame)

    def element_size(start: int) -> tuple[int, int]:
        pose_off = head + ((-(start + head)) % 8)
        return pose_off, pose_off + 56

    first_pose_off, first_size = element_size(len(body))
    rest_start = len(body) + first_size
    rest_pose_off, rest_size = element_size(rest_start)  # rest_start is 8-aligned
    total = rest_start + (n - 1) * rest_size
    out = np.zeros(4 + total, dtype=np.uint8)
    out[:4] = (0, 1, 0, 0)
    out[4:4 + len(body)] = np.frombuffer(bytes(body), dtype=np.uint8)

    def fill(start: int, count: int, size: int, pose_off: int, rows: slice) -> None:
        region = out[4 + start:4 + start + count * size].reshape(count, size)
        region[:, 0:4] = secs[rows].astype("<i4")[:, None].view(np.uint8)
        region[:, 4:8] = nsecs[rows].astype("<u4")[:, None].view(np.uint8)
        region[:, 8:12] = np.frombuffer(_U32.pack(len(frame)), dtype=np.uint8)
        region[:, 12:head] = np.frombuffer(frame, dtype=np.uint8)
        region[:, pose_off:pose_off + 56] = poses[rows].view(np.uint8)

    fill(len(body), 1, first_size, first_pose_off, slice(0, 1))
    if n > 1:
        fill(rest_start, n - 1, rest_size, rest_pose_off, slice(1, n))
    return out.tobytes()
