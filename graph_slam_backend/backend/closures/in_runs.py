"""Many loop closures of one odometry run re-anchored at once: :meth:`ClosureBook.add` vectorised.

The replay hands the back-end a run of odometry with the closures that arrived among its
messages (:class:`~.batch_intake.ClosureArrivals`); each closure goes in between the run's
messages, with the keyframes made before it in place.  :func:`plan_closures` computes, for all
of them in a few array operations, what :meth:`~.closures.ClosureBook.add` followed by
:meth:`~.closures.ClosureBook.insert` computes for each (the checks, the anchors ``k``, ``l``
by the nearest-keyframe rule of :mod:`.closure_anchoring` among the keyframes there at its
arrival, the odometry at both stamps, ``Z_kl`` and its inverted hypothesis, ``C_kl``), row for
row the same arithmetic; :func:`insert_planned` then adds each at its turn (the edge among
the pending ones in arrival order, the piece boundary where its arrival puts it).

Only *plain* closures are planned: one clock epoch, no trajectory break or segment start, an
uncapped history; stamps set, ``t_i`` kept in the history and before ``t_j``, ``t_j``
covered by the odometry before the closure; not a duplicate (of the graph, the queue or an
earlier closure of the run); a pose and a covariance that the vectorised checks clear
(:mod:`graph_slam_backend.validation.batch_checks`); two distinct anchors; odometry at both
stamps without a gap; a re-anchored covariance surely invertible.  Such a closure is
accepted.  Every other closure is left to :meth:`~.closures.ClosureBook.add` at its turn
(``None`` in the plan), which decides, counts and logs it.  The same closures through
``add`` one at a time give the same graph, counters and outcomes (test_closures_in_runs).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from graph_slam_backend.backend.closures.anchoring import ANCHOR_HORIZON_NS, ClosureArrivals
from graph_slam_backend.backend.odometry.run_intake import internal_poses
from graph_slam_backend.backend.odometry_history import StampOutOfRange
from graph_slam_backend.backend.results import ClosureOutcome, ClosureStatus
from graph_slam_backend.geometry import group
from graph_slam_backend.noise.propagation import parent_to_body_covariance, propagate_covariance
from graph_slam_backend.validation.batch_checks import blocks_of, covariances_cleared, poses_cleared
from graph_slam_backend.validation.covariance import (
    is_clearly_definite_3x3,
    is_clearly_definite_6x6,
)

__all__ = ["closure_arrivals", "insert_planned", "plain_state", "plan_closures"]

#: Whether a re-anchored closure covariance surely converts (as :mod:`.closures` decides it).
_CLEARLY_DEFINITE = {2: is_clearly_definite_3x3, 3: is_clearly_definite_6x6}


def plain_state(book: Any) -> bool:
    """Whether the back-end's state lets closures be planned (see the module docstring)."""
    store, history = book._store, book._history
    return (store.epoch_count <= 1 and history.epoch == 0 and not history.num_breaks
            and not store.segment_starts and not history.capped and len(history) > 0
            and history.held_reset is None)


def _nearest(stamps: np.ndarray, t: np.ndarray, size: np.ndarray,
             horizon: int | None) -> np.ndarray:
    """:meth:`KeyframeStore.nearest` of stamps ``t`` among the first ``size`` keyframes each.

    One epoch, no segment start; the keyframes after ``size`` are all after ``t``.
    """
    k = np.minimum(np.searchsorted(stamps, t), size)
    before = np.maximum(k - 1, 0)
    after = np.minimum(k, stamps.shape[0] - 1)
    at_end = k == size
    late = ~at_end & (stamps[after] - t > horizon) if horizon is not None else False
    nearer_before = (t - stamps[before]) <= (stamps[after] - t)
    out = np.where(at_end | late | nearer_before, before, after)
    return np.where(k == 0, 0, out)


def plan_closures(book: Any, closures: Sequence[tuple], odometry_stamps: Sequence[int],
                  sizes: Sequence[int], stamps: np.ndarray, odometry: np.ndarray) -> list:
    """Plan the plain ones of many closures (``None`` for the others; see the module docstring).

    Parameters
    ----------
    book
        The :class:`~.closures.ClosureBook`.
    closures
        ``(stamp_i, stamp_j, rel_pose7, cov6)`` each, in arrival order.
    odometry_stamps, sizes
        Per closure: the latest odometry stamp and the number of keyframes at its arrival.
    stamps, odometry
        Every keyframe's stamp and odometry pose, those made after the closures' arrivals
        included (the history holds the odometry past every closure).
    """
    n = len(closures)
    if not n or not plain_state(book):
        return [None] * n
    dim, history = book.dim, book._history
    if any(np.size(c[2]) != 7 or c[3] is None or np.size(c[3]) != 36 for c in closures):
        return [None] * n
    ti = np.array([int(c[0]) for c in closures], dtype=np.int64)
    tj = np.array([int(c[1]) for c in closures], dtype=np.int64)
    rel7 = np.array([np.asarray(c[2], float).reshape(7) for c in closures])
    cov36 = np.array([np.asarray(c[3], float).reshape(-1) for c in closures])
    blocks = blocks_of(cov36, dim)
    size = np.asarray(sizes, dtype=np.int64)
    ok = (ti > 0) & (tj > 0) & (ti >= history.oldest_stamp) & (ti < tj)
    ok &= tj <= np.asarray(odometry_stamps, dtype=np.int64)
    ok &= poses_cleared(rel7, book.config.max_translation)
    ok &= covariances_cleared(cov36, blocks, book._limits.max_variance)
    seen = set(book.keys)
    for c in range(n):  # a pair seen before (graph, queue, this run) is left to add()
        pair = (int(ti[c]), int(tj[c]))
        ok[c] &= pair not in seen
        seen.add(pair)
    l_ = _nearest(stamps, tj, size, ANCHOR_HORIZON_NS)
    k = np.minimum(_nearest(stamps, ti, size, None), l_)
    ok &= k != l_
    if not ok.any():
        return [None] * n
    rows = np.flatnonzero(ok)
    k, l_, ti, tj = k[rows], l_[rows], ti[rows], tj[rows]
    try:
        looked = history.lookup(np.concatenate([ti, tj]), book._max_gap_ns, 0)
    except StampOutOfRange:
        return [None] * n
    g = group(dim)
    o_i = np.where((stamps[k] == ti)[:, None], odometry[k], looked[:rows.size])
    o_j = np.where((stamps[l_] == tj)[:, None], odometry[l_], looked[rows.size:])
    z = internal_poses(rel7[rows], dim)
    cov_body = parent_to_body_covariance(blocks[rows], z, dim)
    a, b_inv = g.between(odometry[k], o_i), g.between(odometry[l_], o_j)
    m = np.stack([z, g.inverse(z)], axis=1)  # as sent, and inverted
    both = g.compose(g.compose(a[:, None], m), g.inverse(b_inv)[:, None])
    cov_kl = propagate_covariance(cov_body, g.adjoint(b_inv))
    definite = _CLEARLY_DEFINITE[dim]
    plan: list = [None] * n
    for r, c in enumerate(rows.tolist()):
        if definite(cov_kl[r].tolist()):
            plan[c] = (int(k[r]), int(l_[r]), both[r, 0], both[r, 1], cov_kl[r],
                       int(ti[r]), int(tj[r]))
    return plan


def insert_planned(book: Any, planned: tuple) -> ClosureOutcome:
    """Add a planned closure (:func:`plan_closures`): :meth:`ClosureBook.add` accepting it."""
    k, l_, z_kl, z_inverted, cov_kl, stamp_i, stamp_j = planned
    counters = book._counters
    counters.values["closures_received"] += 1
    edge = book._store.add_loop_closure(k, l_, z_kl, None, cov_kl)
    book.edge_stamps[edge] = (stamp_i, stamp_j)
    book.keys.add((stamp_i, stamp_j))
    book.unverified.add(edge)
    book.inverted[edge] = z_inverted
    counters.count("closures_accepted")
    return ClosureOutcome(ClosureStatus.ACCEPTED, None, edge, (k, l_))


def closure_arrivals(book: Any, closures: Sequence[tuple]) -> ClosureArrivals:
    """Make the :class:`ClosureArrivals` of ``(position, stamp_i, stamp_j, rel_pose7, cov6)``.

    Each taken by :meth:`ClosureBook.add <.closures.ClosureBook.add>` at the odometry stamp of
    its arrival, or planned with the others of its run (:func:`plan_closures`,
    :func:`insert_planned`).
    """
    def take(c: int, odometry_stamp: int | None) -> ClosureOutcome:
        _, stamp_i, stamp_j, rel_pose7, cov6 = closures[c]
        return book.add(stamp_i, stamp_j, rel_pose7, cov6, None, odometry_stamp)

    def plan(inside: list[int], *arrival: Any) -> list:
        return plan_closures(book, [closures[c][1:] for c in inside], *arrival)

    return ClosureArrivals([c[0] for c in closures], [c[2] for c in closures], take, plan,
                           lambda planned: insert_planned(book, planned))
