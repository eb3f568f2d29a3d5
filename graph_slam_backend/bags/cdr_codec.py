"""Fast CDR codecs of the two hot messages of an offline replay (numpy; rosbags as fallback).

``typestore.deserialize_cdr`` costs ~15 us per ``PoseWithCovarianceStamped``, more than the
rest of an offline replay step.  :func:`decode_pose_with_covariance` reads the fields the
back-end needs straight from the CDR bytes (~1-2 us), and :func:`encode_path` serializes a
``nav_msgs/Path`` with numpy, byte-identical to ``serialize_cdr(make_path(...))`` (tests check
both against rosbags).  Anything that is not little-endian plain CDR falls back to rosbags.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from graph_slam_backend.bags.typestore import jazzy_typestore
from msg_adapters import ODOMETRY_TYPE, POSE_WITH_COVARIANCE_TYPE

__all__ = ["POSE_WITH_COVARIANCE_TYPES", "decode_pose_with_covariance", "encode_path"]

#: Type names the fast decoder understands (the pose part of both).
POSE_WITH_COVARIANCE_TYPES = (POSE_WITH_COVARIANCE_TYPE, ODOMETRY_TYPE)

#: Encapsulation header of little-endian plain CDR.
_CDR_LE = b"\x00\x01"
_SEC_NSEC_LEN = struct.Struct("<iII")
_U32 = struct.Struct("<I")


def decode_pose_with_covariance(
    data: bytes | memoryview, msgtype: str, typestore: Any = None
) -> tuple[int, str, str | None, np.ndarray, np.ndarray]:
    """Decode the pose part of a ``PoseWithCovarianceStamped`` or ``nav_msgs/Odometry`` message.

    Reads little-endian plain CDR directly (header stamp and frame, the child frame of an
    ``Odometry``, the 7 pose values and the 36 covariance values); other encodings go
    through ``typestore.deserialize_cdr``.

    Parameters
    ----------
    data
        The message's CDR bytes (with the 4-byte encapsulation header).
    msgtype
        Its full type name; types other than :data:`POSE_WITH_COVARIANCE_TYPES` go to
        ``typestore``.
    typestore
        ``rosbags`` typestore of the fallback (default: Jazzy).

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
        if msgtype == ODOMETRY_TYPE:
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
    """:func:`decode_pose_with_covariance` through ``typestore.deserialize_cdr``."""
    store = typestore or jazzy_typestore()
    msg = store.deserialize_cdr(buf, msgtype)
    stamp = msg.header.stamp
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    pose7 = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=float)
    cov = np.asarray(msg.pose.covariance, dtype=float).reshape(-1)
    child = getattr(msg, "child_frame_id", None)
    return stamp.sec * 1_000_000_000 + stamp.nanosec, msg.header.frame_id, child, pose7, cov


def _cdr_string(text: str) -> bytes:
    """Encode a CDR string: ``uint32`` length (with the NUL), the UTF-8 bytes, NUL."""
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

    Returns
    -------
    bytes
        The CDR message, encapsulation header included.

    Raises
    ------
    ValueError
        If the shapes do not match or a pose stamp does not fit int32 seconds.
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
