"""Bounded, stamp-sorted history of odometry poses with lookup and interpolation by stamp.

Interpolation
-------------
Between the two messages ``a``, ``b`` bracketing a stamp ``t`` (``t_a < t < t_b``), with
``s = (t - t_a) / (t_b - t_a)``:

* translation: linear, ``p = p_a + s (p_b - p_a)`` (in the odom frame);
* rotation: 2D ``theta = theta_a + s * wrap(theta_b - theta_a)`` (shortest way);
  3D spherical linear interpolation (slerp) of the quaternions along the shorter arc.

This is what tf2 does between two transforms.  At a message stamp (``s = 0``) the message's
pose is returned exactly.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import group

__all__ = ["OdometryHistory", "StampOutOfRange"]


class StampOutOfRange(LookupError):
    """A stamp outside the kept history.

    Attributes
    ----------
    reason
        ``'too_old'`` (before the oldest kept message; it may have been evicted),
        ``'too_new'`` (after the newest message) or ``'empty'``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class OdometryHistory:
    """Odometry poses kept for re-anchoring stamps, bounded by count and by age.

    Appends are amortized O(1): the kept window slides inside a buffer that is compacted
    (or grown) only when it reaches the end.

    Parameters
    ----------
    pose_size
        3 (2D) or 7 (3D).
    max_size
        Maximum number of messages kept (>= 2).
    max_age_ns
        Messages older than ``newest - max_age_ns`` are dropped (``None``: no age bound).
    """

    def __init__(self, pose_size: int, max_size: int, max_age_ns: int | None = None) -> None:
        if max_size < 2:
            raise ValueError(f"max_size must be >= 2, got {max_size}")
        self.pose_size = pose_size
        self.dim = 2 if pose_size == 3 else 3
        self.max_size = int(max_size)
        self.max_age_ns = None if max_age_ns is None else int(max_age_ns)
        capacity = min(self.max_size, 1024) * 2
        self._stamps = np.zeros(capacity, dtype=np.int64)
        self._poses = np.zeros((capacity, pose_size))
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def clear(self) -> None:
        """Forget every message."""
        self._start = self._end = 0

    @property
    def stamps(self) -> np.ndarray:
        """Kept stamps, increasing, ``(n,)`` int64 (a view)."""
        return self._stamps[self._start:self._end]

    @property
    def poses(self) -> np.ndarray:
        """Kept poses, ``(n, pose_size)`` (a view)."""
        return self._poses[self._start:self._end]

    @property
    def oldest_stamp(self) -> int | None:
        """Stamp of the oldest kept message (``None`` if empty)."""
        return int(self._stamps[self._start]) if len(self) else None

    @property
    def newest_stamp(self) -> int | None:
        """Stamp of the newest message (``None`` if empty)."""
        return int(self._stamps[self._end - 1]) if len(self) else None

    def append(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Add a message; its stamp must be newer than the newest kept one.

        Raises
        ------
        ValueError
            If ``stamp_ns`` is not strictly increasing.
        """
        if self._end > self._start and stamp_ns <= self._stamps[self._end - 1]:
            raise ValueError(f"odometry stamp {stamp_ns} is not newer than the last one")
        if self._end == self._stamps.shape[0]:
            self._make_room()
        self._stamps[self._end] = stamp_ns
        self._poses[self._end] = pose
        self._end += 1
        self._evict(stamp_ns)

    def _make_room(self) -> None:
        n = len(self)
        capacity = self._stamps.shape[0]
        if n > capacity // 2:
            capacity = 2 * capacity
            stamps = np.zeros(capacity, dtype=np.int64)
            poses = np.zeros((capacity, self.pose_size))
        else:
            stamps, poses = self._stamps, self._poses
        stamps[:n] = self._stamps[self._start:self._end]
        poses[:n] = self._poses[self._start:self._end]
        self._stamps, self._poses = stamps, poses
        self._start, self._end = 0, n

    def _evict(self, newest: int) -> None:
        if self._end - self._start > self.max_size:
            self._start = self._end - self.max_size
        if self.max_age_ns is None:
            return
        cutoff = newest - self.max_age_ns
        if self._stamps[self._start] >= cutoff:
            return
        if self._stamps[self._start + 1] >= cutoff:  # the usual case: one message expires
            self._start += 1
            return
        self._start += int(
            np.searchsorted(self._stamps[self._start:self._end], cutoff, side="left")
        )

    def contains(self, stamp_ns: int) -> bool:
        """Whether ``stamp_ns`` lies within ``[oldest_stamp, newest_stamp]``."""
        return len(self) > 0 and self.oldest_stamp <= stamp_ns <= self.newest_stamp

    def lookup(self, stamps_ns: np.ndarray | int) -> np.ndarray:
        """Odometry poses at stamps (interpolated; exact at message stamps).

        Parameters
        ----------
        stamps_ns
            One stamp or an array of stamps (int nanoseconds).

        Returns
        -------
        numpy.ndarray
            ``(pose_size,)`` or ``(..., pose_size)``.

        Raises
        ------
        StampOutOfRange
            If any stamp is outside the kept history (``reason`` says which side).
        """
        t = np.asarray(stamps_ns, dtype=np.int64)
        if not len(self):
            raise StampOutOfRange("empty", "no odometry received yet")
        stamps = self.stamps
        if np.any(t < stamps[0]):
            raise StampOutOfRange(
                "too_old",
                f"stamp {int(t.min())} is older than the kept odometry (oldest {int(stamps[0])})",
            )
        if np.any(t > stamps[-1]):
            raise StampOutOfRange(
                "too_new",
                f"stamp {int(t.max())} is newer than the latest odometry ({int(stamps[-1])})",
            )
        poses = self.poses
        hi = np.searchsorted(stamps, t, side="left")
        at = np.minimum(hi, len(stamps) - 1)
        exact = stamps[at] == t
        lo = np.maximum(hi - 1, 0)
        b = np.where(exact, at, hi)
        a = np.where(exact, at, lo)
        span = (stamps[b] - stamps[a]).astype(float)
        s = np.where(exact, 0.0, (t - stamps[a]).astype(float) / np.where(exact, 1.0, span))
        return group(self.dim).interpolate(poses[a], poses[b], s)
