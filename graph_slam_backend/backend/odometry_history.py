"""Stamp-sorted history of odometry poses with lookup and interpolation by stamp.

Every accepted odometry message since the start of the run is kept by default, so a loop
closure to any place visited before is re-anchored exactly as a recent one.  Storage is two
flat arrays (int64 stamps, float64 poses) that double when full: 64 bytes a message in 3D
(32 in 2D), at most twice that in capacity, e.g. one hour of 50 Hz 3D odometry (180 000
messages) in 16.8 MB.  Appends are amortized O(1), lookups O(log n) (``searchsorted``).
A count cap and an age cap remain available for memory-constrained robots.

Interpolation
-------------
Between the two messages ``a``, ``b`` bracketing a stamp ``t`` (``t_a < t < t_b``), with
``s = (t - t_a) / (t_b - t_a)``:

* translation: linear, ``p = p_a + s (p_b - p_a)`` (in the odom frame);
* rotation: 2D ``theta = theta_a + s * wrap(theta_b - theta_a)`` (shortest way);
  3D spherical linear interpolation (slerp) of the quaternions along the shorter arc.

This is what tf2 does between two transforms.  At a message stamp (``s = 0``) the message's
pose is returned exactly.  The history never interpolates across a *gap* (two consecutive
messages further apart than the ``max_gap_ns`` of :meth:`OdometryHistory.lookup`: messages
lost, the front-end paused) nor across a *break* (:meth:`OdometryHistory.mark_break`: a
new trajectory segment starts); a stamp strictly inside either raises
:class:`StampOutOfRange` with reason ``'in_gap'``.

Clock epochs
------------
A clock reset starts a new *epoch* (see :class:`OdometryHistory`): the messages of the
older epochs are kept in the same arrays and a stamp is read in the epoch it belongs to
(which epoch that is, for a loop closure, is decided by
:mod:`graph_slam_backend.backend.closures.clock_epochs`), so a closure back to a place stamped in an
older clock is re-anchored exactly as any other.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import group
from graph_slam_backend.graph.growable import GrowableArray

__all__ = ["OdometryHistory", "StampOutOfRange", "format_stamp"]

_INITIAL_CAPACITY = 2048


def format_stamp(stamp_ns: int) -> str:
    """Format an integer-nanosecond stamp as exact seconds, e.g. ``'1700000000.050000000 s'``."""
    stamp_ns = int(stamp_ns)
    sign = "-" if stamp_ns < 0 else ""
    whole, frac = divmod(abs(stamp_ns), 1_000_000_000)
    return f"{sign}{whole}.{frac:09d} s"


class StampOutOfRange(LookupError):
    """A stamp the history cannot resolve.

    Attributes
    ----------
    reason
        ``'too_old'`` (before the oldest kept message), ``'too_new'`` (after the newest
        message), ``'empty'`` (no message kept) or ``'in_gap'`` (strictly between two
        messages that are not interpolated across: a gap or a break).
    stamp
        The offending stamp (ns; ``None`` for ``'empty'``).
    bracket
        For ``'in_gap'``: the stamps ``(t_a, t_b)`` of the two messages around it.
    across_break
        For ``'in_gap'``: whether the two messages are on either side of a break.
    """

    def __init__(
        self,
        reason: str,
        message: str,
        stamp: int | None = None,
        bracket: tuple[int, int] | None = None,
        across_break: bool = False,
    ) -> None:
        super().__init__(message)
        self.reason = reason
        self.stamp = stamp
        self.bracket = bracket
        self.across_break = across_break


class OdometryHistory:
    """Odometry poses kept for re-anchoring stamps, optionally bounded by count and age.

    Appends are amortized O(1): the buffer doubles when full; with a cap the kept window
    slides inside it and is compacted only when it reaches the end.

    Clock epochs
    ------------
    A clock reset (:meth:`mark_break` with ``clock_reset=True``, or a break whose first
    stamp is not newer than the last one) starts a new *epoch*: the older messages are
    kept, in the same flat arrays, and the stamps increase within each epoch.  Epochs are
    numbered from 0 (:attr:`epoch` is the current one; :meth:`continue_epochs` carries the
    numbering over a resume), and :meth:`lookup` / :meth:`segment_of` take the epoch a
    stamp is to be read in (default: the current one); a lookup is ``searchsorted`` within
    that epoch's slice, O(log n).  With the age cap, an older epoch's messages age as if
    each epoch ended where the next began (the time across a reset is unknown, taken as 0).

    Parameters
    ----------
    pose_size
        3 (2D) or 7 (3D).
    max_size
        Maximum number of messages kept; 0 (the default) keeps every message.
    max_age_ns
        Messages older than ``newest - max_age_ns`` are dropped (``None``: no age bound).
    """

    def __init__(self, pose_size: int, max_size: int = 0, max_age_ns: int | None = None) -> None:
        if max_size < 0 or max_size == 1:
            raise ValueError(f"max_size must be 0 (unbounded) or >= 2, got {max_size}")
        self.pose_size = pose_size
        self.dim = 2 if pose_size == 3 else 3
        self.max_size = int(max_size)
        self.max_age_ns = None if max_age_ns is None else int(max_age_ns)
        self._capped = self.max_size > 0 or self.max_age_ns is not None
        capacity = min(self.max_size, _INITIAL_CAPACITY // 2) * 2 or _INITIAL_CAPACITY
        self._stamps = np.zeros(capacity, dtype=np.int64)
        self._poses = np.zeros((capacity, pose_size))
        self._breaks = GrowableArray((), np.int64)  # message number of each segment's first
        self._epoch_starts: list[int] = [0]  # message number of each epoch's first message
        self._first_epoch = 0
        self._break_pending = False
        self._reset_pending = False
        self._base = 0  # message number (since the start) of buffer slot 0
        self._start = 0
        self._end = 0
        self.evicted = 0
        """Number of messages dropped by the caps so far."""
        self.clock_resets = 0
        """Number of clock epochs started after the first."""
        self.held_reset: tuple[int, int] | None = None
        """First and last stamp of a backward stamp jump the intake holds (a clock reset
        not confirmed yet; ``None``: none), so that loop closures stamped in that clock
        can wait for it."""

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def stamps(self) -> np.ndarray:
        """Kept stamps, ``(n,)`` int64, increasing within each epoch (a view)."""
        return self._stamps[self._start:self._end]

    @property
    def poses(self) -> np.ndarray:
        """Kept poses, ``(n, pose_size)`` (a view)."""
        return self._poses[self._start:self._end]

    @property
    def epoch(self) -> int:
        """Number of the current clock epoch (0 until the first clock reset)."""
        return self._first_epoch + len(self._epoch_starts) - 1

    @property
    def oldest_stamp(self) -> int | None:
        """Stamp of the oldest kept message (``None`` if empty)."""
        return int(self._stamps[self._start]) if len(self) else None

    @property
    def newest_stamp(self) -> int | None:
        """Stamp of the newest message (``None`` if empty)."""
        return int(self._stamps[self._end - 1]) if len(self) else None

    @property
    def capped(self) -> bool:
        """Whether a count or an age cap may drop messages."""
        return self._capped

    @property
    def num_breaks(self) -> int:
        """Number of :meth:`mark_break` breaks taken (segments after the first)."""
        return self._breaks.size

    @property
    def nbytes(self) -> int:
        """Bytes held by the history's arrays (capacity included)."""
        return self._stamps.nbytes + self._poses.nbytes + self._breaks.view().base.nbytes

    def continue_epochs(self, count: int) -> None:
        """Continue the epoch numbers of a resumed run that had ``count`` epochs (empty only)."""
        if len(self) or self._breaks.size:
            raise ValueError("continue_epochs() is for an empty history")
        self._first_epoch = max(int(count) - 1, 0)

    def mark_break(self, clock_reset: bool = False) -> None:
        """Start a new trajectory segment: the next message is not interpolated to the last.

        Call it before the first message of the new segment (clock reset, teleport, restart).
        Messages before the break stay exact.  With ``clock_reset``, or if the first stamp
        after it is not newer than the last one, the next message also starts a new clock
        epoch (:attr:`clock_resets` counts them); the older epochs are kept.
        """
        self._break_pending = True
        self._reset_pending = self._reset_pending or clock_reset

    def append(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Add a message; its stamp must be newer than the newest one (in its epoch).

        Raises
        ------
        ValueError
            If ``stamp_ns`` is not newer and no :meth:`mark_break` came before it.
        """
        end = self._end
        newer = end == self._start or stamp_ns > self._stamps[end - 1]
        if not newer and not self._break_pending:
            raise ValueError(
                f"odometry stamp {format_stamp(stamp_ns)} is not newer than the last one"
            )
        if end == self._stamps.shape[0]:
            self._make_room()
            end = self._end
        self._stamps[end] = stamp_ns
        self._poses[end] = pose
        self._end = end + 1
        if self._break_pending:
            number = self._base + end
            if (self._reset_pending or not newer) and number > self._epoch_starts[-1]:
                self._epoch_starts.append(number)
                self.clock_resets += 1
            self._break_pending = self._reset_pending = False
            self._breaks.append_one(number)
        if self._capped:
            self._evict(stamp_ns)

    def extend(self, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
        """Add messages with increasing stamps, as :meth:`append` one after the other.

        One copy when no break is pending and no cap applies; else :meth:`append` per
        message (each cap evicts as it goes).
        """
        count = stamps_ns.shape[0]
        end = self._end
        if self._capped or self._break_pending or not count or (
                end > self._start and stamps_ns[0] <= self._stamps[end - 1]) or (
                count > 1 and not (np.diff(stamps_ns) > 0).all()):
            for stamp, pose in zip(stamps_ns.tolist(), poses, strict=True):
                self.append(stamp, pose)
            return
        if end + count > self._stamps.shape[0]:
            self._make_room(end + count - self._start)
            end = self._end
        self._stamps[end:end + count] = stamps_ns
        self._poses[end:end + count] = poses
        self._end = end + count

    def _make_room(self, needed: int = 0) -> None:
        """Double the buffer if over half full (or until it holds ``needed``), else compact it."""
        n = len(self)
        capacity = self._stamps.shape[0]
        if n > capacity // 2 or needed > capacity:
            capacity = 2 * capacity
            while capacity < needed:
                capacity *= 2
            stamps = np.zeros(capacity, dtype=np.int64)
            poses = np.zeros((capacity, self.pose_size))
        else:
            stamps, poses = self._stamps, self._poses
        stamps[:n] = self._stamps[self._start:self._end]
        poses[:n] = self._poses[self._start:self._end]
        self._stamps, self._poses = stamps, poses
        self._base += self._start
        self._start, self._end = 0, n

    def _evict(self, newest: int) -> None:
        start = self._start
        if self.max_size and self._end - start > self.max_size:
            start = self._end - self.max_size
        if self.max_age_ns is not None:
            start = self._age_start(start, newest - self.max_age_ns)
        self.evicted += start - self._start
        self._start = start

    def _age_start(self, start: int, cutoff: int) -> int:
        """First slot kept by the age cap (older epochs age on from the next one's start)."""
        current = self._epoch_starts[-1] - self._base
        if start >= current:
            if self._stamps[start] < cutoff:
                start += int(np.searchsorted(self._stamps[start:self._end], cutoff, side="left"))
            return start
        # a few epochs at most: shift each older one so that it ends where the next begins
        bounds = [start, *(s - self._base for s in self._epoch_starts if s - self._base > start),
                  self._end]
        shifts = [0] * (len(bounds) - 1)
        for k in range(len(shifts) - 2, -1, -1):
            first_next = bounds[k + 1]
            shifts[k] = shifts[k + 1] + int(self._stamps[first_next]) - int(
                self._stamps[first_next - 1]
            )
        for k, shift in enumerate(shifts):
            a, b = bounds[k], bounds[k + 1]
            if int(self._stamps[b - 1]) + shift >= cutoff:
                return a + int(np.searchsorted(self._stamps[a:b], cutoff - shift, side="left"))
        return self._end - 1

    def eviction_cap(self, stamp_ns: int) -> str | None:
        """Name the cap that dropped the odometry at ``stamp_ns`` (older than the kept ones).

        Returns
        -------
        str or None
            ``'max_age'`` (older than ``newest - max_age_ns``), ``'max_size'`` (dropped by
            the count cap) or ``None`` (the history never held it).
        """
        if not self.evicted:
            return None
        newest = self.newest_stamp
        if self.max_age_ns is not None and newest is not None and \
                stamp_ns < newest - self.max_age_ns:
            return "max_age"
        return "max_size" if self.max_size else "max_age"

    # ----------------------------------------------------------------- epochs
    def _epoch_slots(self, epoch: int | None) -> tuple[int, int]:
        """Buffer slots ``[a, b)`` of the kept messages of ``epoch`` (``None``: the current)."""
        index = len(self._epoch_starts) - 1 if epoch is None else int(epoch) - self._first_epoch
        if not 0 <= index < len(self._epoch_starts):
            return self._start, self._start
        a = max(self._epoch_starts[index] - self._base, self._start)
        b = self._end
        if index + 1 < len(self._epoch_starts):
            b = self._epoch_starts[index + 1] - self._base
        return a, max(a, b)

    def epoch_spans(self) -> dict[int, tuple[int, int]]:
        """``{epoch: (oldest kept stamp, newest stamp)}`` of the epochs with kept messages."""
        spans = {}
        for index in range(len(self._epoch_starts)):
            a, b = self._epoch_slots(self._first_epoch + index)
            if b > a:
                spans[self._first_epoch + index] = (int(self._stamps[a]), int(self._stamps[b - 1]))
        return spans

    def oldest_in(self, epoch: int | None) -> int | None:
        """Stamp of the oldest kept message of ``epoch`` (``None``: none kept)."""
        a, b = self._epoch_slots(epoch)
        return int(self._stamps[a]) if b > a else None

    def segment_of(self, stamps_ns: np.ndarray | int, epoch: int | None = None) -> np.ndarray:
        """Trajectory segment index of stamps of ``epoch``: the number of breaks at or before."""
        a, b = self._epoch_slots(epoch)
        after = a + np.searchsorted(self._stamps[a:b], stamps_ns, side="right")
        return np.searchsorted(self._breaks.view(), self._base + after, side="left")

    # ----------------------------------------------------------------- lookup
    def lookup(
        self,
        stamps_ns: np.ndarray | int,
        max_gap_ns: int | None = None,
        epoch: int | None = None,
    ) -> np.ndarray:
        """Odometry poses at stamps (interpolated; exact at message stamps).

        Parameters
        ----------
        stamps_ns
            One stamp or an array of stamps (int nanoseconds).
        max_gap_ns
            Longest span between two consecutive messages that is interpolated across
            (``None``: any).  Spans across a :meth:`mark_break` are never interpolated.
        epoch
            The clock epoch the stamps are read in (``None``: the current one).

        Returns
        -------
        numpy.ndarray
            ``(pose_size,)`` or ``(..., pose_size)``.

        Raises
        ------
        StampOutOfRange
            If any stamp is outside the kept messages of the epoch or inside a gap
            (``reason`` says which; ``'empty'`` when none of the epoch is kept).
        """
        if isinstance(stamps_ns, (int, np.integer)):
            one = self._lookup_one(int(stamps_ns), max_gap_ns, epoch)
            if one is not None:
                return one
        t = np.asarray(stamps_ns, dtype=np.int64)
        lo, hi = self._epoch_slots(epoch)
        if hi == lo:
            what = "since the start" if epoch is None else f"of clock epoch {epoch}"
            raise StampOutOfRange("empty", f"no odometry kept (none received {what})")
        stamps = self._stamps[lo:hi]
        if np.any(t < stamps[0]):
            old = int(t.min())
            raise StampOutOfRange(
                "too_old",
                f"stamp {format_stamp(old)} is older than the kept odometry "
                f"(oldest {format_stamp(stamps[0])})", old,
            )
        if np.any(t > stamps[-1]):
            new = int(t.max())
            raise StampOutOfRange(
                "too_new",
                f"stamp {format_stamp(new)} is newer than the latest odometry "
                f"({format_stamp(stamps[-1])})", new,
            )
        hi_ = np.searchsorted(stamps, t, side="left")
        at = np.minimum(hi_, len(stamps) - 1)
        exact = stamps[at] == t
        b = np.where(exact, at, hi_)
        a = np.where(exact, at, np.maximum(hi_ - 1, 0))
        self._check_gaps(t, stamps[a], stamps[b], self._base + lo + b, exact, max_gap_ns)
        span = (stamps[b] - stamps[a]).astype(float)
        s = np.where(exact, 0.0, (t - stamps[a]).astype(float) / np.where(exact, 1.0, span))
        poses = self._poses[lo:hi]
        return group(self.dim).interpolate(poses[a], poses[b], s)

    def _lookup_one(self, t: int, max_gap_ns: int | None, epoch: int | None) -> np.ndarray | None:
        """:meth:`lookup` of one stamp on plain ints, or ``None`` (out of range, in a gap).

        The same interpolation call as :meth:`lookup` (bit for bit); whatever would raise is
        left to :meth:`lookup` (``None``), which raises it.
        """
        lo, hi = self._epoch_slots(epoch)
        stamps = self._stamps
        if hi == lo or not int(stamps[lo]) <= t <= int(stamps[hi - 1]):
            return None
        b = lo + int(np.searchsorted(stamps[lo:hi], t))
        t_b = int(stamps[b])
        if t_b == t:
            return group(self.dim).interpolate(self._poses[b], self._poses[b], 0.0)
        t_a = int(stamps[b - 1])
        if max_gap_ns is not None and t_b - t_a > max_gap_ns:
            return None
        breaks = self._breaks.view()
        if breaks.shape[0] and int(breaks[min(int(np.searchsorted(breaks, self._base + b)),
                                              breaks.shape[0] - 1)]) == self._base + b:
            return None
        return group(self.dim).interpolate(self._poses[b - 1], self._poses[b],
                                           float(t - t_a) / float(t_b - t_a))

    def _check_gaps(
        self,
        t: np.ndarray,
        t_a: np.ndarray,
        t_b: np.ndarray,
        number_b: np.ndarray,
        exact: np.ndarray,
        max_gap_ns: int | None,
    ) -> None:
        """Raise ``'in_gap'`` for the first stamp interpolated across a gap or a break."""
        breaks = self._breaks.view()
        if max_gap_ns is None and not breaks.shape[0]:
            return
        bad = np.zeros(t.shape, dtype=bool) if max_gap_ns is None else (t_b - t_a) > max_gap_ns
        across = np.zeros(t.shape, dtype=bool)
        if breaks.shape[0]:
            pos = np.minimum(np.searchsorted(breaks, number_b), breaks.shape[0] - 1)
            across = breaks[pos] == number_b
        bad = (bad | across) & ~exact
        if not np.any(bad):
            return
        first = np.flatnonzero(bad.ravel())[0]
        stamp, lo, hi = (int(x.ravel()[first]) for x in (t, t_a, t_b))
        kind = "a trajectory break" if across.ravel()[first] else (
            f"a gap of {(hi - lo) / 1e9:.3f} s"
        )
        raise StampOutOfRange(
            "in_gap",
            f"stamp {format_stamp(stamp)} falls in {kind} between the odometry at "
            f"{format_stamp(lo)} and {format_stamp(hi)}", stamp, (lo, hi),
            bool(across.ravel()[first]),
        )
