"""Which keyframes a loop closure's stamps go to, independently of when the closure arrives.

A closure's older stamp ``t_i`` goes to the keyframe nearest it, its newer stamp ``t_j`` to
the keyframe nearest it among those up to ``t_j + ANCHOR_HORIZON_NS`` (ties: the older one),
each in its own trajectory segment, and ``k`` is never later than ``l``.  The rule names
keyframes by their stamps only, so the node (closures interleaved with the odometry as they
arrive) and a replay of its bag (in record order) anchor every closure alike, provided the
closure waits until the answer cannot change any more: a keyframe at or after ``t_j``
exists, or the odometry has passed ``t_j + ANCHOR_HORIZON_NS``, or ``2 t_j - s`` where
``s`` is the stamp of the keyframe before ``t_j`` (a later keyframe would be farther than
that one).  Only closures sent within a keyframe interval of the newest odometry wait, for
at most the horizon of odometry; at the end of a replay the waiting ones are inserted with
the keyframes there are (:meth:`~.closures.ClosureBook.drain` with ``final``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from graph_slam_backend.backend.keyframe_store import KeyframeStore
from graph_slam_backend.backend.odometry_history import OdometryHistory

__all__ = [
    "ANCHOR_HORIZON_NS",
    "ClosureArrivals",
    "anchor_settled",
    "keyframe_near",
    "settled_with",
]

#: How far (ns) after a closure's newer stamp a keyframe may lie and still be its anchor.
ANCHOR_HORIZON_NS = 1_000_000_000


def anchor_settled(store: KeyframeStore, stamp_j: int, epoch_j: int,
                   odometry_stamp: int) -> bool:
    """Whether no keyframe made after ``odometry_stamp`` can become ``stamp_j``'s anchor.

    ``stamp_j`` is in clock epoch ``epoch_j`` and covered by the odometry (``stamp_j <=
    odometry_stamp`` in that epoch, the current one).
    """
    return settled_with(store.newest_stamp_in(epoch_j), stamp_j, odometry_stamp)


def settled_with(newest: int | None, stamp_j: int, odometry_stamp: int) -> bool:
    """:func:`anchor_settled` given ``newest``, the stamp of the epoch's newest keyframe."""
    if newest is None or newest >= stamp_j:
        return True
    return odometry_stamp >= min(stamp_j + ANCHOR_HORIZON_NS, 2 * stamp_j - newest)


def keyframe_near(store: KeyframeStore, history: OdometryHistory, stamp: int, epoch: int,
                  horizon: int | None = None) -> int | None:
    """Find the keyframe nearest ``stamp`` in its epoch and trajectory segment (``None``: none).

    ``horizon`` as in :meth:`~.keyframe_store.KeyframeStore.nearest`.
    """
    k = store.nearest(stamp, epoch, horizon)
    if not history.num_breaks:
        return k
    kf = store.stamps.view()
    segment = history.segment_of(stamp, epoch)
    if history.segment_of(kf[k], epoch) == segment:
        return k
    other = k + 1 if kf[k] < stamp else k - 1
    if 0 <= other < store.size and store.epoch_of(other) == store.epoch_of(k) and \
            history.segment_of(kf[other], epoch) == segment:
        return other
    return None


class ClosureArrivals:
    """Loop closures that arrived among a batch's odometry, each taken at its arrival's state.

    Closure ``c`` arrived after message ``positions[c] - 1`` and before message
    ``positions[c]`` (``positions`` increasing); ``take(c, odometry_stamp)`` puts it into
    the back-end (``odometry_stamp``: the latest accepted odometry stamp then) and returns
    its outcome, kept in :attr:`outcomes` in order.

    A run of common-path messages (:meth:`~.batch_intake.BatchedOdometryIntake.add_batch`)
    goes on past a closure when the closure cannot wait in the queue: its newer stamp
    ``stamps_j[c]`` is covered by the odometry before it and its anchor is settled by the
    keyframes made before it (:func:`settled_with`).  Such a closure is taken between the
    run's messages, with the keyframes up to its arrival in place (and the history up to it,
    or past it where it reads only stamps it covers), so it goes into the graph (or is
    rejected) exactly as it would have between two runs; otherwise the run ends before it.
    ``plan`` (optional) plans many at once and ``insert`` adds a planned one
    (:mod:`.closure_batch`); :attr:`planned` holds the plans waiting.
    """

    def __init__(self, positions: Sequence[int], stamps_j: Sequence[int],
                 take: Callable[[int, int | None], Any],
                 plan: Callable[..., list] | None = None,
                 insert: Callable[[Any], Any] | None = None) -> None:
        self.positions = [int(p) for p in positions]
        self.stamps_j = [int(t) for t in stamps_j]
        self._take = take
        self.plan, self._insert = plan, insert
        self.planned: dict[int, Any] = {}
        self.outcomes: list[Any] = []

    def take_until(self, position: int, odometry_stamp: int | None) -> None:
        """Take the closures that arrived before message ``position`` (planned ones as planned)."""
        while len(self.outcomes) < len(self.positions) and \
                self.positions[len(self.outcomes)] <= position:
            c = len(self.outcomes)
            planned = self.planned.pop(c, None)
            self.outcomes.append(self._take(c, odometry_stamp) if planned is None
                                 else self._insert(planned))

    def inside_run(self, start: int, end: int) -> list[int]:
        """Return the waiting closures that arrived inside messages ``start .. end - 1``."""
        return [c for c in range(len(self.outcomes), len(self.positions))
                if start < self.positions[c] < end]

    def positions_inside(self, start: int, end: int) -> list[int]:
        """Distinct positions of the waiting closures inside messages ``start .. end - 1``."""
        out: list[int] = []
        for p in self.positions[len(self.outcomes):]:
            if p >= end:
                break
            if p > start and (not out or out[-1] != p):
                out.append(p)
        return out

    def inside(self, start: int, end: int) -> bool:
        """Whether a waiting closure arrived inside messages ``start .. end - 1``."""
        return bool(self.positions_inside(start, end))

    def run_stop(self, stamps: np.ndarray, start: int, end: int, keyframes: list[int],
                 newest: int | None) -> int:
        """Where a run of messages ``start .. end - 1`` must end for its closures.

        ``keyframes``: the messages of the run that make a keyframe; ``newest``: the newest
        keyframe stamp before the run.  Returns the first closure position inside the run
        at which the closure could wait in the queue, else ``end``.
        """
        k = 0
        for c in range(len(self.outcomes), len(self.positions)):
            p = self.positions[c]
            if p >= end:
                break
            if p <= start:
                continue
            while k < len(keyframes) and keyframes[k] < p:
                newest = int(stamps[keyframes[k]])
                k += 1
            covered = int(stamps[p - 1])
            if self.stamps_j[c] > covered or not settled_with(newest, self.stamps_j[c], covered):
                return p
        return end
