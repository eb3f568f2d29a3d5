"""The readable part of a damaged MCAP file: cut short (no summary, no footer), or a bad chunk.

``rosbags`` opens an MCAP file through its footer and summary, so a bag cut by a power cut
(even at 99 % of its length) is refused.  :class:`SalvagedMcap` scans the file from its
start, record by record, and stops at the first record that is cut short or fails a check
(length, opcode, decompression, checksum); every message before it is read, in the order
``rosbags`` uses (log time; ties in file order).  Of a chunk that is damaged, the complete
message records before the damage are recovered (a chunk cut by the end of the file is one;
a chunk whose checksum does not match is dropped whole, since the damage could be anywhere).
:class:`SalvageReport` says what was read and what was lost.

:class:`SalvagedMcap` has the part of the ``rosbags.rosbag2.Reader`` interface that
:class:`~graph_slam_backend.bags.bag_io.bag_reader.BagReader` uses (``open``, ``close``,
``connections``, ``messages``, ``start_time``, ``end_time``, ``message_count``) plus
``custom_data``.  The file is mapped read-only: it is never written.
"""

from __future__ import annotations

import heapq
import mmap
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["MAGIC", "SalvageReport", "SalvagedMcap", "rosbag2_custom_data"]

#: The 8 bytes an MCAP file starts (and ends) with.
MAGIC = b"\x89MCAP0\r\n"
_NS = 1_000_000_000
_MAXSIZE = 2**63 - 1
_OP_LEN = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_METADATA, _DATA_END = 0x0C, 0x0F
_RECORD_NAMES = {
    0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message",
    0x06: "chunk", 0x07: "message index", 0x08: "chunk index", 0x09: "attachment",
    0x0A: "attachment index", 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index",
    0x0E: "summary offset", 0x0F: "data end",
}


class DamagedRecord(Exception):
    """A record that is cut short or fails a check (ends the scan)."""


@dataclass(frozen=True)
class SalvageReport:
    """What a scan of a damaged MCAP file read and what it lost.

    Attributes
    ----------
    path
        The file.
    file_bytes
        Its size.
    read_bytes
        Bytes read: the file up to the first damaged record, and of a damaged uncompressed
        chunk up to the end of the last message recovered.
    messages
        Messages read (every channel), ``recovered`` of them from the damaged chunk.
    chunks
        Chunks read whole.
    data_complete
        The end of the data section was reached: no message is lost (only the summary,
        the index or the footer).
    problem
        What stopped the scan, with the byte offset.
    lost_span_ns
        Log-time span ``(start, end)`` that the damaged chunk declares (some of its
        messages are lost), or ``None``.
    reader_error
        Why ``rosbags`` refused the file.
    last_log_time_ns
        Log time of the last message read, or ``None``.
    """

    path: str
    file_bytes: int
    read_bytes: int
    messages: int
    recovered: int
    chunks: int
    data_complete: bool
    problem: str
    lost_span_ns: tuple[int, int] | None = None
    reader_error: str = ""
    last_log_time_ns: int | None = None

    @property
    def skipped_bytes(self) -> int:
        """Bytes after the first damaged record (not read, or read only in part)."""
        return self.file_bytes - self.read_bytes

    def describe(self) -> str:
        """One sentence for a warning: what was read, what was lost and why."""
        head = f"damaged MCAP file (rosbags: {self.reader_error or 'unreadable'}): "
        if self.data_complete:
            return (head + f"every message was read ({self.messages}, in {self.chunks} "
                    f"chunks); {self.problem} ({self.skipped_bytes} bytes skipped)")
        share = 100.0 * self.skipped_bytes / self.file_bytes if self.file_bytes else 0.0
        text = head + f"read {self.messages} messages"
        if self.recovered:
            text += f" ({self.recovered} of them from the damaged chunk)"
        text += (f", the first {self.read_bytes} of {self.file_bytes} bytes; the remaining "
                 f"{self.skipped_bytes} bytes ({share:.1f} %) are lost: {self.problem}")
        if self.lost_span_ns is not None:
            start, end = self.lost_span_ns
            text += f"; the damaged chunk spans log time {start / _NS:.3f}-{end / _NS:.3f} s"
        if self.last_log_time_ns is not None:
            text += f"; no message after log time {self.last_log_time_ns / _NS:.3f} s was read"
        return text

    def as_dict(self) -> dict[str, Any]:
        """Return the report as JSON-ready values (with ``skipped_bytes``)."""
        out = asdict(self)
        out["skipped_bytes"] = self.skipped_bytes
        out["lost_span_ns"] = None if self.lost_span_ns is None else list(self.lost_span_ns)
        return out


class _Cursor:
    """Bounded little-endian reads from a record body; :class:`DamagedRecord` past its end."""

    def __init__(self, buf: bytes, what: str) -> None:
        self.buf, self.pos, self.what = buf, 0, what

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.buf):
            raise DamagedRecord(f"{self.what} is cut short")
        out = self.buf[self.pos:self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt: struct.Struct) -> tuple:
        return fmt.unpack(self.take(fmt.size))

    def blob(self) -> bytes:
        return self.take(self.unpack(_U32)[0])

    def string(self) -> str:
        try:
            return self.blob().decode()
        except UnicodeDecodeError as exc:
            raise DamagedRecord(f"{self.what}: {exc}") from None

    def string_map(self) -> dict[str, str]:
        inner = _Cursor(self.blob(), self.what)
        out = {}
        while inner.pos < len(inner.buf):
            key = inner.string()
            out[key] = inner.string()
        return out


@dataclass
class _Segment:
    """A run of records holding messages, in file order: a chunk's content, or loose messages.

    ``load`` returns the records' bytes; ``counts`` are messages per channel id, between
    log times ``start_ns`` and ``end_ns``.
    """

    start_ns: int = _MAXSIZE
    end_ns: int = 0
    counts: dict[int, int] = field(default_factory=dict)
    load: Callable[[], bytes] | None = None
    stop: int = 0  # loose messages: file offset after the last one


def _decompress(compression: str, data: bytes) -> bytes:
    """Decompress a chunk's records; a cut stream gives the part that decompresses."""
    try:
        if compression == "":
            return data
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(data)
    except Exception as exc:  # the codecs' own error types
        raise DamagedRecord(f"chunk does not decompress ({compression}): {exc}") from None
    raise DamagedRecord(f"unsupported chunk compression {compression!r}")


class SalvagedMcap:
    """Read the readable part of a damaged MCAP file (see the module docstring).

    Parameters
    ----------
    path
        The ``.mcap`` file.
    custom_data
        ``custom_data`` to report when the file's own ``rosbag2`` metadata record is lost
        (e.g. from the bag folder's ``metadata.yaml``).
    reader_error
        Why ``rosbags`` refused the file (for the report).
    """

    def __init__(self, path: str | Path, custom_data: dict[str, str] | None = None,
                 reader_error: str = "") -> None:
        self.path = Path(path)
        self.custom_data: dict[str, str] = dict(custom_data or {})
        self.reader_error = reader_error
        self.connections: list[Any] = []
        self.report: SalvageReport | None = None
        self._file: Any = None
        self._buf: Any = b""
        self._schemas: dict[int, tuple[str, str, str]] = {}
        self._channels: dict[int, tuple[int, str, str, dict[str, str]]] = {}
        self._segments: list[_Segment] = []

    # -- rosbags.rosbag2.Reader interface -------------------------------------------
    def open(self) -> None:
        """Map the file read-only, scan it and build the connections and the report."""
        self._file = self.path.open("rb")
        size = self.path.stat().st_size
        self._buf = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        try:
            self.report = self._scan()
        except BaseException:
            self.close()
            raise
        self.connections = self._connections()

    def close(self) -> None:
        """Unmap and close the file."""
        if isinstance(self._buf, mmap.mmap):
            self._buf.close()
        self._buf = b""
        if self._file is not None:
            self._file.close()
            self._file = None

    @property
    def message_count(self) -> int:
        """Messages read (every channel with a known type)."""
        return sum(c.msgcount for c in self.connections)

    @property
    def start_time(self) -> int:
        """Log time of the first message read (``2**63 - 1`` if none)."""
        return min((s.start_ns for s in self._segments if s.counts), default=_MAXSIZE)

    @property
    def end_time(self) -> int:
        """Log time just after the last message read (0 if none)."""
        ends = [s.end_ns for s in self._segments if s.counts]
        return max(ends) + 1 if ends else 0

    def messages(self, connections: Collection[Any] = ()) -> Iterator[tuple[Any, int, bytes]]:
        """Yield ``(connection, log_time_ns, data)`` of ``connections`` (all if empty).

        In the order ``rosbags`` gives an MCAP file: each segment's messages sorted by log time
        (stable), segments merged by log time, ties in file order.
        """
        wanted = {c.id: c for c in (connections or self.connections)}
        sources = [self._segment_messages(k, seg, wanted) for k, seg in enumerate(self._segments)
                   if any(seg.counts.get(cid) for cid in wanted)]
        for log_time, _, _, conn, data in heapq.merge(*sources):
            if conn is not None:
                yield conn, log_time, data

    # -- messages ---------------------------------------------------------------------
    @staticmethod
    def _segment_messages(index: int, seg: _Segment, wanted: dict[int, Any]) -> Iterator[tuple]:
        """Yield a segment's wanted messages, loaded when the merge reaches its start time."""
        yield seg.start_ns, index, -1, None, None
        raw = seg.load()
        found = []
        for op, body, end in _records(raw):
            if op == _MESSAGE:
                cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(raw, body)
                if cid in wanted:
                    found.append((log_time, index, len(found), wanted[cid],
                                  raw[body + _MESSAGE_HEAD.size:end]))
        found.sort(key=lambda m: m[0])
        yield from ((t, i, k, c, d) for k, (t, i, _, c, d) in enumerate(found))

    def _connections(self) -> list[Any]:
        """``rosbags`` connections of the channels that have a schema (message counts read)."""
        from rosbags.interfaces import (
            Connection,
            ConnectionExtRosbag2,
            MessageDefinition,
            MessageDefinitionFormat,
        )
        from rosbags.rosbag2.metadata import parse_qos

        formats = {"ros2msg": MessageDefinitionFormat.MSG, "ros2idl": MessageDefinitionFormat.IDL,
                   "omgidl": MessageDefinitionFormat.IDL}
        counts: dict[int, int] = {}
        for seg in self._segments:
            for cid, n in seg.counts.items():
                counts[cid] = counts.get(cid, 0) + n
        out = []
        for cid, (schema_id, topic, encoding, meta) in sorted(self._channels.items()):
            if schema_id not in self._schemas:
                continue
            name, schema_encoding, text = self._schemas[schema_id]
            msgdef = MessageDefinition(formats.get(schema_encoding, MessageDefinitionFormat.NONE),
                                       text)
            qos = parse_qos(meta["offered_qos_profiles"]) if meta.get(
                "offered_qos_profiles") else []
            out.append(Connection(cid, topic, name, msgdef, "", counts.get(cid, 0),
                                  ConnectionExtRosbag2(encoding, qos), self))
        return out

    # -- the scan ---------------------------------------------------------------------
    def _scan(self) -> SalvageReport:
        """Read records from the start to the first damaged one; return the report."""
        buf, size = self._buf, len(self._buf)
        if bytes(buf[:8]) != MAGIC and not MAGIC.startswith(bytes(buf[:8])):
            raise ValueError(f"{self.path} is not an MCAP file (it does not start with the "
                             "MCAP magic)")
        pos, chunks, loose = 8, 0, _Segment()
        state: dict[str, Any] = {"recovered": 0, "span": None, "complete": False}
        try:
            if size < 8:
                raise DamagedRecord(f"the file ends at byte {size}, inside the magic")
            while True:
                if pos == size:
                    raise DamagedRecord(f"the file ends at byte {pos} without the data end "
                                        "record and the footer (cut at a record boundary)")
                op, body, end = _next_record(buf, pos)
                if op != _MESSAGE:
                    self._flush(loose)
                    loose = _Segment()
                if op == _CHUNK:
                    chunks += self._chunk(buf, pos, body, end, state)
                elif end > size:
                    raise DamagedRecord(f"the {_record_name(op)} record at byte {pos} "
                                        f"({end - body} bytes) is cut short by the end of file")
                elif op == _MESSAGE:
                    self._loose_message(loose, buf, body, end)
                elif op in (_DATA_END, _FOOTER):
                    state["complete"] = True
                    raise DamagedRecord(f"the summary section or the footer after byte {pos} "
                                        "is unreadable")
                else:
                    self._metadata_record(op, bytes(buf[body:end]), pos)
                pos = end
        except DamagedRecord as exc:
            self._flush(loose)
            problem = str(exc)
        ends = [seg.end_ns for seg in self._segments if seg.counts]
        return SalvageReport(
            str(self.path), size, min(state.get("read_to", pos), size),
            sum(sum(seg.counts.values()) for seg in self._segments), state["recovered"],
            chunks, state["complete"], problem, state["span"], self.reader_error,
            max(ends) if ends else None)

    def _flush(self, loose: _Segment) -> None:
        """Keep a run of loose (unchunked) message records as a segment."""
        if loose.counts:
            self._segments.append(loose)

    def _loose_message(self, loose: _Segment, buf: Any, body: int, end: int) -> None:
        """Add a loose message record (``body``..``end`` of the file) to the current run."""
        if end - body < _MESSAGE_HEAD.size:
            raise DamagedRecord(f"message record at byte {body - 9} is too short")
        cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(buf, body)
        if loose.load is None:
            first = body - 9
            loose.load = lambda: self._buf[first:loose.stop]
        loose.stop = end
        _count(loose, cid, log_time)

    def _metadata_record(self, op: int, body: bytes, pos: int) -> None:
        """Read a header, schema, channel or metadata record (skip others)."""
        cursor = _Cursor(body, f"{_record_name(op)} record at byte {pos}")
        if op == _HEADER:
            profile = cursor.string()
            if profile != "ros2":
                raise ValueError(f"{self.path}: MCAP profile is {profile!r}, not 'ros2'")
        elif op == _SCHEMA:
            (sid,) = cursor.unpack(_U16)
            self._schemas[sid] = (cursor.string(), cursor.string(), cursor.string())
        elif op == _CHANNEL:
            cid, sid = cursor.unpack(_U16) + cursor.unpack(_U16)
            self._channels[cid] = (sid, cursor.string(), cursor.string(), cursor.string_map())
        elif op == _METADATA and cursor.string() == "rosbag2":
            entries = cursor.string_map()
            self.custom_data = rosbag2_custom_data(entries.get("serialized_metadata", "")) \
                or self.custom_data

    def _chunk(self, buf: Any, pos: int, body: int, end: int, state: dict) -> int:
        """Read the chunk record at ``pos``; return 1, or raise after recovering what it can."""
        size = len(buf)
        cut = end > size
        cursor = _Cursor(bytes(buf[body:min(end, size)]), f"chunk record at byte {pos}")
        start_ns, end_ns, raw_size, crc = cursor.unpack(_CHUNK_HEAD)
        state["span"] = (start_ns, end_ns)
        compression = cursor.string()
        (length,) = cursor.unpack(_U64)
        data = cursor.buf[cursor.pos:cursor.pos + length]
        if len(data) < length and not cut:
            raise DamagedRecord(f"chunk record at byte {pos}: its data overruns the record")
        raw = _decompress(compression, data)
        whole = not cut and len(raw) == raw_size
        if whole and crc and zlib.crc32(raw) != crc:
            raise DamagedRecord(f"chunk record at byte {pos}: checksum mismatch (dropped whole)")
        seg = _Segment()
        good, problem = self._chunk_content(raw, seg, pos)
        if whole and problem is None:
            offset = body + cursor.pos
            seg.load = lambda: _decompress(compression, bytes(self._buf[offset:offset + length]))
            self._segments.append(seg)
            state["span"] = None
            return 1
        content = raw[:good]
        seg.load = lambda: content
        if compression == "":
            state["read_to"] = body + cursor.pos + good
        self._flush(seg)
        state["recovered"] = sum(seg.counts.values())
        if problem is None:
            problem = (f"chunk record at byte {pos} is cut short by the end of file "
                       f"({size - pos} of {end - pos} bytes present)" if cut else
                       f"chunk record at byte {pos} holds {len(raw)} bytes, not {raw_size}")
        raise DamagedRecord(problem)

    def _chunk_content(self, raw: bytes, seg: _Segment, pos: int) -> tuple[int, str | None]:
        """Count a chunk's messages into ``seg``; ``(bytes parsed, problem or None)``."""
        good = 0
        try:
            for op, body, end in _records(raw):
                if op == _MESSAGE:
                    if end - body < _MESSAGE_HEAD.size:
                        raise DamagedRecord("a message record is too short")
                    cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(raw, body)
                    _count(seg, cid, log_time)
                elif op in (_SCHEMA, _CHANNEL):
                    self._metadata_record(op, raw[body:end], pos)
                good = end
        except DamagedRecord as exc:
            return good, f"chunk record at byte {pos}: {exc} (at byte {good} of its content)"
        return good, None


def _record_name(op: int) -> str:
    """Return the MCAP record type of an opcode."""
    return _RECORD_NAMES.get(op, f"opcode 0x{op:02x}")


def _count(seg: _Segment, cid: int, log_time: int) -> None:
    """Count one message of channel ``cid`` at ``log_time`` into ``seg``."""
    seg.counts[cid] = seg.counts.get(cid, 0) + 1
    seg.start_ns = min(seg.start_ns, log_time)
    seg.end_ns = max(seg.end_ns, log_time)


def _next_record(buf: Any, pos: int) -> tuple[int, int, int]:
    """``(opcode, body start, body end)`` of the record at ``pos`` (the end may lie past EOF)."""
    if len(buf) - pos < _OP_LEN.size:
        raise DamagedRecord(f"the record at byte {pos} is cut short (its 9-byte head)")
    op, length = _OP_LEN.unpack_from(buf, pos)
    if op == 0:
        raise DamagedRecord(f"invalid opcode 0x00 at byte {pos} (zero-filled or overwritten)")
    return op, pos + _OP_LEN.size, pos + _OP_LEN.size + length


def _records(raw: bytes) -> Iterator[tuple[int, int, int]]:
    """``(opcode, body start, body end)`` of the records in ``raw``, all whole."""
    pos = 0
    while pos < len(raw):
        op, body, end = _next_record(raw, pos)
        if end > len(raw):
            raise DamagedRecord(f"a {_record_name(op)} record is cut short")
        yield op, body, end
        pos = end


def rosbag2_custom_data(metadata_yaml: str) -> dict[str, str]:
    """``custom_data`` of a rosbag2 ``metadata.yaml`` text (empty if it does not parse).

    The same text is in an MCAP file's ``rosbag2`` metadata record (``serialized_metadata``).
    """
    import yaml

    try:
        info = yaml.safe_load(metadata_yaml)
        custom = info["rosbag2_bagfile_information"].get("custom_data") or {}
        return {str(k): str(v) for k, v in custom.items()}
    except (yaml.YAMLError, TypeError, KeyError, AttributeError):
        return {}
