"""Many odometry messages of one layout decoded at once with numpy (a replay's fast path).

A front-end's odometry messages are alike byte for byte but for the stamp and the doubles:
same frame names, so the same length and the same offsets.  :func:`decode_poses` lays the
messages of a stretch that share the first one's length over the rows of one ``uint8``
matrix, keeps the rows whose non-numeric bytes (encapsulation header, frame names, their
lengths and padding) equal that message's, and reads the stamps and the 43 doubles of those
rows as columns.  Every other message (another length or header, big-endian CDR, a damaged
payload) goes through :func:`~graph_slam_backend.bags.bag_io.cdr_codec.decode_pose_with_covariance`,
the reference, one at a time: the values are the reference's for every message (a test
checks it on the same bytes), so the back-end's checks see exactly what they saw before.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graph_slam_backend.bags.bag_io.cdr_codec import (
    POSE_WITH_COVARIANCE_TYPES,
    decode_pose_with_covariance,
    pose_layout,
)

__all__ = ["DecodedPoses", "decode_pose_stamped", "decode_poses"]

_NS = 1_000_000_000
#: Bytes of the 7 pose doubles and the 36 covariance doubles.
_VALUES = 43 * 8


@dataclass
class DecodedPoses:
    """The decoded messages, one row each (a message that did not decode has ``errors``).

    Attributes
    ----------
    stamps, frames, children
        Per message: header stamp (ns), ``frame_id``, ``child_frame_id`` (``None`` for
        ``PoseWithCovarianceStamped``); ``0`` / ``None`` for a message in ``errors``.
    poses, covariances
        ``(N, 7)`` and ``(N, 36)`` float64, as recorded (rows of ``errors`` are NaN).
    errors
        Message index -> the exception the reference decoder raised.
    """

    stamps: list[int]
    frames: list[str | None]
    children: list[str | None]
    poses: np.ndarray
    covariances: np.ndarray
    errors: dict[int, Exception] = field(default_factory=dict)


def decode_poses(datas: Sequence[bytes | memoryview], msgtype: str,
                 typestore: Any = None) -> DecodedPoses:
    """Decode messages of one type (:data:`~.cdr_codec.POSE_WITH_COVARIANCE_TYPES`).

    Same values as :func:`~.cdr_codec.decode_pose_with_covariance` on each message
    (``typestore``: its fallback's).
    """
    n = len(datas)
    out = DecodedPoses([0] * n, [None] * n, [None] * n, np.full((n, 7), np.nan),
                       np.full((n, 36), np.nan))
    bufs = [d if isinstance(d, bytes) else bytes(d) for d in datas]
    alone = set(range(n))
    if n > 1 and msgtype in POSE_WITH_COVARIANCE_TYPES:
        alone -= _same_layout(bufs, msgtype, out)
    for i in sorted(alone):
        try:
            stamp, frame, child, pose7, cov = decode_pose_with_covariance(bufs[i], msgtype,
                                                                          typestore)
        except Exception as exc:  # undecodable: the caller counts and skips it
            out.errors[i] = exc
            continue
        out.stamps[i], out.frames[i], out.children[i] = stamp, frame, child
        out.poses[i], out.covariances[i] = pose7, cov
    return out


def _same_layout(bufs: list[bytes], msgtype: str, out: DecodedPoses) -> set[int]:
    """Fill ``out``'s rows of the messages laid out as the first one; return their indices."""
    first = bufs[0]
    try:
        if first[:2] != b"\x00\x01":
            return set()
        _, _, frame, child, at = pose_layout(first, msgtype)
    except (struct.error, ValueError, UnicodeDecodeError):
        return set()
    size = len(first)
    if at + _VALUES > size:
        return set()
    rows = [i for i, b in enumerate(bufs) if len(b) == size]
    matrix = np.frombuffer(b"".join([bufs[i] for i in rows]), dtype=np.uint8).reshape(-1, size)
    same = (matrix[:, :4] == matrix[0, :4]).all(axis=1)
    same &= (matrix[:, 12:at] == matrix[0, 12:at]).all(axis=1)
    picked = np.asarray(rows, dtype=np.int64)[same]
    matrix = matrix[same]
    sec = np.ascontiguousarray(matrix[:, 4:8]).view("<i4")[:, 0].astype(np.int64)
    nanosec = np.ascontiguousarray(matrix[:, 8:12]).view("<u4")[:, 0].astype(np.int64)
    values = np.ascontiguousarray(matrix[:, at:at + _VALUES]).view("<f8")
    out.poses[picked] = values[:, :7]
    out.covariances[picked] = values[:, 7:]
    stamps = (sec * _NS + nanosec).tolist()
    for k, i in enumerate(picked.tolist()):
        out.stamps[i], out.frames[i], out.children[i] = stamps[k], frame, child
    return set(picked.tolist())


def decode_pose_stamped(datas: Sequence[bytes | memoryview],
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """Stamps ``(N,)`` (ns, int64) and raw poses ``(N, 7)`` of ``geometry_msgs/PoseStamped``.

    Only when every message is laid out as the first (little-endian plain CDR, the same
    length and the same bytes but for the stamp and the doubles) and every ``nanosec`` is
    below one second: else ``None`` (the caller deserializes them one at a time).  The
    doubles as recorded (the caller validates and normalizes).
    """
    bufs = [d if isinstance(d, bytes) else bytes(d) for d in datas]
    first = bufs[0] if bufs else b""
    if len(first) < 16 or first[:2] != b"\x00\x01":
        return None
    (length,) = struct.unpack_from("<I", first, 12)
    at = 4 + ((12 + length + 7) & ~7)
    size = len(first)
    if at + 56 > size or any(len(b) != size for b in bufs):
        return None
    matrix = np.frombuffer(b"".join(bufs), dtype=np.uint8).reshape(-1, size)
    same = (matrix[:, :4] == matrix[0, :4]).all() and (matrix[:, 12:at] == matrix[0, 12:at]).all()
    if not same:
        return None
    sec = np.ascontiguousarray(matrix[:, 4:8]).view("<i4")[:, 0].astype(np.int64)
    nanosec = np.ascontiguousarray(matrix[:, 8:12]).view("<u4")[:, 0].astype(np.int64)
    if (nanosec >= _NS).any():
        return None
    return sec * _NS + nanosec, np.ascontiguousarray(matrix[:, at:at + 56]).view("<f8").copy()
