"""Writing rosbag2 bags (version 9, MCAP storage, CDR) with ``rosbags``: no ROS installation.

:class:`BagWriter` writes a rosbag2 folder ``OUT/`` with ``OUT/OUT.mcap`` and a
``metadata.yaml`` of the shape rosbag2 Jazzy's reader requires: ``version: 9``,
``storage_identifier: mcap``, per topic ``serialization_format: cdr``, the
``type_description_hash`` (RIHS01) and ``offered_qos_profiles`` as a YAML sequence with
string enums (``keep_last``, ``reliable``, ``transient_local``...; the v9 form), plus
``relative_file_paths``, ``files``, ``custom_data`` and ``ros_distro``.  The MCAP file uses the
``ros2`` profile: ``ros2msg`` schemas, ``cdr`` channels whose metadata carries
``offered_qos_profiles`` (as ``ros2 bag record`` writes them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from graph_slam_backend.bags.bag_io.bag_file import BagFile
from graph_slam_backend.bags.bag_io.qos import DEFAULT_QOS
from graph_slam_backend.bags.bag_io.typestore import jazzy_typestore

__all__ = ["BagWriter"]

#: ``custom_data['writer']`` of every bag written here (the public module of bag I/O).
WRITER_NAME = "graph_slam_backend.bags.bag_io"


class BagWriter(BagFile):
    """Write a rosbag2 (version 9, MCAP) bag folder.

    :meth:`open` (or ``with``) creates the folder and the storage file; :meth:`close`
    finishes the MCAP file (index, summary) and writes ``metadata.yaml``; when the ``with``
    block raises, the bag is aborted (:meth:`abort`).

    Parameters
    ----------
    path
        Folder to create (must not exist); holds ``metadata.yaml`` and ``<name>.mcap``.
    typestore
        ``rosbags`` typestore for serialization and message definitions (default: Jazzy).
    custom_data
        String key/values for ``metadata.yaml``'s ``custom_data``.
    compression
        ``'zstd'``: MCAP chunk compression (rosbag2's ``storage`` compression: the bag's
        metadata says none, the ``.mcap`` chunks are zstd, which rosbags, the ``mcap``
        readers, ``ros2 bag`` and Foxglove read); ``None``: uncompressed, as
        ``ros2 bag record`` writes by default.
    """

    def __init__(
        self,
        path: str | Path,
        typestore: Any = None,
        custom_data: Mapping[str, str] | None = None,
        compression: str | None = None,
    ) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        if compression not in (None, "zstd"):
            raise ValueError(f"compression must be None or 'zstd', got {compression!r}")
        self.path = Path(path)
        handle = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compression == "zstd":
            handle.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        super().__init__(handle)
        self.compression = compression
        self.typestore = typestore or jazzy_typestore()
        self._custom = dict(custom_data or {})
        self._connections: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self.counts: dict[str, int] = {}

    def _opened(self) -> None:
        """Record the custom data (and this writer's name) in the new bag."""
        self._custom.setdefault("writer", WRITER_NAME)
        for key, value in self._custom.items():
            self._handle.set_custom_data(str(key), str(value))

    def abort(self) -> None:
        """Stop without writing the index or ``metadata.yaml``."""
        if self._open:
            self._handle.abort()
            self._open = False

    def _close_after_error(self) -> None:
        """Abort the bag (:meth:`abort`) after an exception in the ``with`` block."""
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
            :data:`~graph_slam_backend.bags.bag_io.qos.DEFAULT_QOS` (reliable, volatile, keep
            last 10).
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
        self._connections[name] = self._handle.add_connection(
            name, msgtype, typestore=self.typestore, offered_qos_profiles=profiles
        )
        self._types[name] = msgtype
        self.counts[name] = 0

    def has_topic(self, name: str) -> bool:
        """Whether ``name`` was added."""
        return name in self._connections

    def write_raw(self, topic: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Write serialized CDR bytes with the given log (record) time."""
        self._handle.write(self._connections[topic], int(log_time_ns), data)
        self.counts[topic] += 1

    def write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        """Serialize a ``rosbags`` message with the typestore and write it."""
        data = self.typestore.serialize_cdr(msg, self._types[topic])
        self.write_raw(topic, log_time_ns, data)
