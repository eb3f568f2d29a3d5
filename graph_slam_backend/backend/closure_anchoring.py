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

from graph_slam_backend.backend.keyframe_store import KeyframeStore
from graph_slam_backend.backend.odometry_history import OdometryHistory

__all__ = ["ANCHOR_HORIZON_NS", "anchor_settled", "keyframe_near"]

#: How far (ns) after a closure's newer stamp a keyframe may lie and still be its anchor.
ANCHOR_HORIZON_NS = 1_000_000_000


def anchor_settled(store: KeyframeStore, stamp_j: int, epoch_j: int,
                   odometry_stamp: int) -> bool:
    """Whether no keyframe made after ``odometry_stamp`` can become ``stamp_j``'s anchor.

    ``stamp_j`` is in clock epoch ``epoch_j`` and covered by the odometry (``stamp_j <=
    odometry_stamp`` in that epoch, the current one).
    """
    newest = store.newest_stamp_in(epoch_j)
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
