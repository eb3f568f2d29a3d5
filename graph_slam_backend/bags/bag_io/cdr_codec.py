"""Fast CDR codecs of the two hot messages of an offline replay (numpy; rosbags as fallback).

``typestore.deserialize_cdr`` costs ~15 us per ``PoseWithCovarianceStamped``, more than the
rest of an offline replay step.  :func:`decode_pose_with_covariance` reads the fields the
back-end needs straight from the CDR bytes (~1-2 us; tests check it against rosbags).
Anything that is not little-endian plain CDR falls back to rosbags.  :func:`encode_path`
(the other direction, shared with the node) lives in :mod:`msg_adapters.serialized`.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from graph_slam_backend.bags.bag_io.typestore import jazzy_typestore
from msg_adapters import ODOMETRY_TYPE, POSE_WITH_COVARIANCE_TYPE
from msg_adapters.serialized import encode_path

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
        sec, nanosec, frame, child, at = pose_layout(buf, msgtype)
        values = np.frombuffer(buf, dtype="<f8", count=43, offset=at)
    except (struct.error, ValueError, UnicodeDecodeError):
        return _decode_slow(buf, msgtype, typestore)
    return sec * 1_000_000_000 + nanosec, frame, child, values[:7], values[7:]


def pose_layout(buf: bytes, msgtype: str) -> tuple[int, int, str, str | None, int]:
    """Read the header of a little-endian plain CDR message of :data:`POSE_WITH_COVARIANCE_TYPES`.

    Returns ``(sec, nanosec, frame_id, child_frame_id, at)``: ``at`` is the offset in
    ``buf`` of the 43 doubles (pose, covariance), which the caller reads.  Raises
    ``struct.error``, ``UnicodeDecodeError`` (or ``ValueError``) on bytes that do not parse.
    """
    sec, nanosec, length = _SEC_NSEC_LEN.unpack_from(buf, 4)
    off = 12 + length  # relative to the end of the 4-byte encapsulation header
    frame = buf[16:16 + length - 1].decode()
    child = None
    if msgtype == ODOMETRY_TYPE:
        off = (off + 3) & ~3
        (clen,) = _U32.unpack_from(buf, 4 + off)
        child = buf[8 + off:8 + off + clen - 1].decode()
        off += 4 + clen
    return sec, nanosec, frame, child, 4 + ((off + 7) & ~7)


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
