"""The loop closure path: checks, the waiting queue, re-anchoring onto keyframes, duplicates.

Data flow
---------
:meth:`ClosureBook.add` (:meth:`Backend.add_loop_closure`) takes ``Z``, the pose of the
robot at ``t_j`` (newer) in the robot frame at ``t_i`` (older).  It is re-expressed between
the keyframes ``k``, ``l`` nearest to ``t_i`` and ``t_j`` through the recorded odometry
(treated as exact):

    Z_kl = inv(O_k) O(t_i) * Z * inv(O(t_j)) O_l

where ``O(t)`` is the odometry pose at ``t`` (interpolated between the bracketing
messages, see :mod:`graph_slam_backend.backend.odometry_history`; exact at a message stamp,
and a keyframe's own stamp is always exact even after the history dropped it).  With
``B = inv(O(t_j)) O_l`` and ``Z_kl = A Z B``, a right perturbation of ``Z`` becomes
``Ad(B^-1)`` times itself on ``Z_kl``, so ``C_kl = Ad(B^-1) C Ad(B^-1)^T``.  A closure whose
newer stamp the odometry has not reached yet waits in the queue; each accepted odometry
message lets through those it covers (:meth:`ClosureBook.drain`).

Covariance frames
-----------------
Loop closure covariances are ROS pose covariances along the axes of the robot frame at
``t_i`` (the message's header frame); they are rotated into the body frame at ``t_j``
(``diag(R^T, R^T) C diag(R, R)``) when the closure is received, and become an information
matrix once, when the re-anchored edge is made.

Rejections
----------
A rejected closure changes nothing but the counters (``closures_rejected_<reason>``) and the
list of recent rejections (:meth:`Backend.rejected_closures`), and logs a warning naming the
reason.  Reasons: the stamp and pose reasons of the odometry path, ``stamp_order``,
``duplicate`` (same stamp pair as one in the graph, the queue, or removed by the gate),
``unknown_stamp`` (before the first odometry), ``too_old`` (outside the kept history and
not a keyframe stamp), ``future_stamp`` (more than ``closure_future_seconds`` ahead of the
odometry; nearer ones wait in the queue), ``queue_full``, ``self_loop``, the covariance
reasons of :func:`~graph_slam_backend.backend.measurements.checked_covariance` (the same
validator as odometry; ``all_zero`` gets ``loop_default_stddev`` by default), those of
:func:`~graph_slam_backend.noise.information.covariance_to_information` for a re-anchored
covariance that cannot be inverted, and ``inconsistent`` (the consistency gate, see
:mod:`.optimization`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_slam_backend.backend.counters import LOG, WarnOnce
from graph_slam_backend.backend.keyframe_store import renumbered
from graph_slam_backend.backend.measurements import (
    INTERNAL_POSE,
    checked_covariance,
    covariance_message,
    edge_information,
)
from graph_slam_backend.backend.odometry_history import StampOutOfRange
from graph_slam_backend.backend.outcomes import ClosureOutcome, ClosureStatus
from graph_slam_backend.backend.parts import BackendPart, SharedState
from graph_slam_backend.geometry import group
from graph_slam_backend.noise.information import InvalidCovarianceError
from graph_slam_backend.noise.propagation import (
    parent_to_body_covariance,
    propagate_covariance,
    stddev_covariance,
)
from graph_slam_backend.validation.pose import check_pose7, stamp_reason
from graph_slam_backend.validation.reasons import Reason

__all__ = ["ClosureBook", "PendingClosure"]


@dataclass
class PendingClosure:
    """A validated loop closure, before it is re-anchored (waiting in the queue or not)."""

    stamp_i: int
    stamp_j: int
    measurement: np.ndarray  # internal pose (p,)
    cov_body: np.ndarray  # (d, d), body frame at t_j, ROS order
    defaulted: bool


class ClosureBook(BackendPart):
    """Loop closures: checks, queue, insertion into the graph, and their bookkeeping.

    Attributes
    ----------
    queue
        Closures waiting for the odometry to cover their newer stamp.
    rejected
        Recent rejections ``(keyframe_k, keyframe_l, reason)`` (``rejected_closures_kept``).
    edge_stamps
        ``{closure edge: (t_i, t_j)}`` of the closures in the graph.
    keys
        Stamp pairs in the graph or the queue (duplicates are refused).
    unverified
        Closure edges not yet through the consistency gate.
    """

    def __init__(self, shared: SharedState) -> None:
        super().__init__(shared)
        config = shared.config
        self._default_cov = stddev_covariance(config.loop_default_stddev, self.dim)
        self._warn_once = WarnOnce()
        self._future_ns = (
            None if math.isinf(config.closure_future_seconds)
            else int(round(config.closure_future_seconds * 1e9))
        )
        self.queue: deque[PendingClosure] = deque()
        self.rejected: deque[tuple[int, int, str]] = deque(maxlen=config.rejected_closures_kept)
        self.edge_stamps: dict[int, tuple[int, int]] = {}
        self.keys: set[tuple[int, int]] = set()
        self.unverified: set[int] = set()

    # ----------------------------------------------------------------- rejections
    def reject(
        self,
        reason: str,
        message: str,
        stamp_i: int | None = None,
        stamp_j: int | None = None,
        detail: str | None = None,
    ) -> ClosureOutcome:
        """Count and log a rejected closure; remember its keyframes if it has stamps."""
        self._counters.count(f"closures_rejected_{reason}")
        LOG.warning("loop closure rejected (%s): %s", reason, message)
        pair = None
        if stamp_i is not None and stamp_j is not None and self._store.size:
            k, l_ = self._store.nearest(stamp_i), self._store.nearest(stamp_j)
            if k != l_:
                pair = (k, l_)
                self.rejected.append((k, l_, reason))
        return ClosureOutcome(ClosureStatus.REJECTED, reason, None, pair, detail)

    def count_rejected(
        self, reason: str, message: str = "", detail: str | None = None
    ) -> ClosureOutcome:
        """Count a closure rejected before :meth:`add` as received and rejected."""
        self._counters.values["closures_received"] += 1
        return self.reject(reason, message or reason, detail=detail)

    # ----------------------------------------------------------------- new closures
    def add(
        self,
        stamp_i_ns: int,
        stamp_j_ns: int,
        rel_pose7: Any,
        cov6: Any,
        frame_id: str | None,
        odometry_stamp: int | None,
    ) -> ClosureOutcome:
        """Take a loop closure (:meth:`Backend.add_loop_closure`).

        ``odometry_stamp`` is the stamp of the latest accepted odometry message (``None``:
        none yet): a closure newer than it waits in the queue.
        """
        self._counters.values["closures_received"] += 1
        checked = self._check(int(stamp_i_ns), int(stamp_j_ns), rel_pose7, cov6, frame_id)
        if isinstance(checked, ClosureOutcome):
            return checked
        ti, tj = checked.stamp_i, checked.stamp_j
        early = self._early_stamp_problem(ti)
        if early is not None:
            return self.reject(early[0], early[1], ti, tj)
        if odometry_stamp is None or tj > odometry_stamp:
            return self._enqueue(checked, odometry_stamp)
        return self.insert(checked)

    def _check(
        self, ti: int, tj: int, rel_pose7: Any, cov6: Any, frame_id: str | None
    ) -> PendingClosure | ClosureOutcome:
        """Validate a closure (stamps, frame, pose, covariance); return it or the rejection."""
        cfg = self.config
        if frame_id is not None and frame_id != cfg.base_frame:
            return self.reject(
                Reason.BAD_FRAME, f"frame_id {frame_id!r} is not base_frame {cfg.base_frame!r}"
            )
        if ti <= 0 or tj <= 0:
            return self.reject(stamp_reason(min(ti, tj)), f"stamps ({ti}, {tj} ns) are not set")
        if ti >= tj:
            return self.reject(
                Reason.STAMP_ORDER, f"stamp_i {ti} ns must be older than stamp_j {tj} ns"
            )
        if (ti, tj) in self.keys:
            return self.reject(
                Reason.DUPLICATE, f"a closure between {ti} and {tj} ns was already received",
                ti, tj,
            )
        raw, detail, problem = check_pose7(rel_pose7, cfg.max_translation)
        if raw is None:
            return self.reject(
                Reason.INVALID_POSE, f"relative pose ({detail}): {problem}", ti, tj, detail
            )
        z = INTERNAL_POSE[self.dim](raw)
        block, problem = checked_covariance(cov6, self.dim, self._limits.max_variance)
        if problem is not None:
            if problem != Reason.ALL_ZERO or cfg.unknown_covariance_loop == "reject":
                return self.reject(problem, covariance_message(problem), ti, tj)
            self._warn_once(
                "loop_all_zero",
                "loop closure covariance is all zero (unknown): using loop_default_stddev "
                "(warned once)",
            )
        if block is None:
            return PendingClosure(ti, tj, z, self._default_cov.copy(), True)
        return PendingClosure(ti, tj, z, parent_to_body_covariance(block, z, self.dim), False)

    def _enqueue(self, c: PendingClosure, odometry_stamp: int | None) -> ClosureOutcome:
        """Queue a closure ahead of the odometry, unless too far ahead or the queue is full."""
        if self._is_too_far_ahead(c.stamp_j, odometry_stamp):
            return self._reject_future(c, odometry_stamp, "the latest odometry")
        if len(self.queue) >= self.config.closure_queue_size:
            return self.reject(
                Reason.QUEUE_FULL,
                f"stamp_j {c.stamp_j} ns is ahead of the odometry and the queue holds "
                f"{len(self.queue)} closures",
                c.stamp_i, c.stamp_j,
            )
        self.queue.append(c)
        self.keys.add((c.stamp_i, c.stamp_j))
        self._counters.count("closures_queued")
        return ClosureOutcome(ClosureStatus.QUEUED)

    def _reject_future(
        self, c: PendingClosure, odometry_stamp: int | None, what: str
    ) -> ClosureOutcome:
        """Reject a closure too far ahead of the odometry (``what``: how to name it)."""
        return self.reject(
            Reason.FUTURE_STAMP,
            f"stamp_j {c.stamp_j} ns is more than closure_future_seconds "
            f"({self.config.closure_future_seconds} s) ahead of {what} ({odometry_stamp} ns)",
            c.stamp_i, c.stamp_j,
        )

    def _is_too_far_ahead(self, stamp_j: int, odometry_stamp: int | None) -> bool:
        """Whether ``stamp_j`` is beyond ``closure_future_seconds`` past the odometry."""
        if self._future_ns is None or odometry_stamp is None:
            return False
        return stamp_j - odometry_stamp > self._future_ns

    def _early_stamp_problem(self, ti: int) -> tuple[str, str] | None:
        """Reject the older stamp before queueing if it can already never be resolved."""
        if not self._store.size:
            return None
        first = int(self._store.stamps.view()[0])
        if ti < first:
            return (
                Reason.UNKNOWN_STAMP, f"stamp_i {ti} ns is before the first odometry ({first} ns)"
            )
        if self._store.is_keyframe_stamp(ti):
            return None
        oldest = self._history.oldest_stamp
        if oldest is not None and ti < oldest:
            return Reason.TOO_OLD, f"stamp_i {ti} ns is older than the kept odometry ({oldest} ns)"
        return None

    # ----------------------------------------------------------------- into the graph
    def _odometry_at(self, stamp: int, keyframe: int) -> np.ndarray:
        """Odometry pose at ``stamp`` (exact at keyframe stamps, else from the history)."""
        exact = self._store.exact_odometry(stamp, keyframe)
        return self._history.lookup(stamp) if exact is None else exact

    def insert(self, c: PendingClosure) -> ClosureOutcome:
        """Re-anchor a validated closure between keyframes and add it to the graph."""
        store = self._store
        if not store.size:
            return self.reject(Reason.UNKNOWN_STAMP, "no odometry received yet")
        if c.stamp_i < int(store.stamps.view()[0]):
            return self.reject(
                Reason.UNKNOWN_STAMP, f"stamp_i {c.stamp_i} ns is before the first odometry"
            )
        k, l_ = store.nearest(c.stamp_i), store.nearest(c.stamp_j)
        if k == l_:
            return self.reject(
                Reason.SELF_LOOP,
                f"both stamps ({c.stamp_i}, {c.stamp_j} ns) are nearest to keyframe {k}",
            )
        try:
            o_i = self._odometry_at(c.stamp_i, k)
            o_j = self._odometry_at(c.stamp_j, l_)
        except StampOutOfRange as exc:  # 'empty' = history lost at a resume: too old as well
            reason = Reason.TOO_OLD if exc.reason == "empty" else exc.reason
            return self.reject(reason, str(exc), c.stamp_i, c.stamp_j)
        g = group(self.dim)
        kf_odom = store.odometry.view()
        a = g.between(kf_odom[k], o_i)
        b_inv = g.between(kf_odom[l_], o_j)
        z_kl = g.compose(g.compose(a, c.measurement), g.inverse(b_inv))
        cov_kl = propagate_covariance(c.cov_body, g.adjoint(b_inv))
        try:
            info = edge_information(cov_kl, self.dim, self._limits, "loop closure covariance")
        except InvalidCovarianceError as exc:
            return self.reject(exc.reason, str(exc), c.stamp_i, c.stamp_j)
        edge = store.add_loop_closure(k, l_, z_kl, info)
        self.edge_stamps[edge] = (c.stamp_i, c.stamp_j)
        self.keys.add((c.stamp_i, c.stamp_j))
        self.unverified.add(edge)
        self._counters.count("closures_accepted")
        if c.defaulted:
            self._counters.count("closures_default_covariance")
        return ClosureOutcome(ClosureStatus.ACCEPTED, None, edge, (k, l_))

    def drain(self, stamp: int) -> int:
        """Insert the waiting closures whose newer stamp the odometry now covers."""
        added = 0
        keep: deque[PendingClosure] = deque()
        while self.queue:
            c = self.queue.popleft()
            if c.stamp_j > stamp:
                if not self._is_too_far_ahead(c.stamp_j, stamp):
                    keep.append(c)
                    continue
                # queued before any odometry arrived, too far ahead of it
                self.keys.discard((c.stamp_i, c.stamp_j))
                self._reject_future(c, stamp, "the odometry")
                continue
            self.keys.discard((c.stamp_i, c.stamp_j))
            added += self.insert(c).accepted
        self.queue = keep
        return added

    # ----------------------------------------------------------------- edge removal
    def forget_edges(self, removed: np.ndarray) -> None:
        """Drop removed closure edges (sorted, unique) and renumber the remaining ones.

        Their stamp pairs stay in :attr:`keys`: a closure removed by the gate is a duplicate
        if it comes again.
        """
        gone = set(removed.tolist())
        kept = [e for e in self.edge_stamps if e not in gone]
        new = renumbered(np.asarray(kept, dtype=np.int64), removed).tolist()
        self.edge_stamps = {n: self.edge_stamps[o] for o, n in zip(kept, new, strict=True)}
        still = np.asarray([e for e in self.unverified if e not in gone], dtype=np.int64)
        self.unverified = set(renumbered(still, removed).tolist())
