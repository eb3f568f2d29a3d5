"""The loop closure path: checks, the waiting queue, re-anchoring onto keyframes, duplicates.

Data flow
---------
:meth:`ClosureBook.add` (:meth:`Backend.add_loop_closure`) takes ``Z``, the pose of the
robot at ``t_j`` (newer) in the robot frame at ``t_i`` (older), and re-expresses it between
keyframes ``k``, ``l`` near ``t_i``, ``t_j`` (:mod:`.closure_anchoring`: a rule of stamps, so
the topics' interleaving does not matter), through the recorded odometry (treated as exact):

    Z_kl = inv(O_k) O(t_i) * Z * inv(O(t_j)) O_l

where ``O(t)`` is the odometry pose at ``t`` (interpolated between the bracketing
messages, see :mod:`graph_slam_backend.backend.odometry_history`; exact at a message stamp,
and a keyframe's own stamp is always exact even after the history dropped it).  The history
keeps the whole run by default, so ``t_i`` may be any stamp since the first odometry; it is
never interpolated across a gap longer than ``max_interpolation_gap`` nor across a
trajectory break, and ``k`` (``l``) is in the trajectory segment of ``t_i`` (``t_j``), so
that ``inv(O_k) O(t_i)`` never spans a break.  With ``B = inv(O(t_j)) O_l`` and
``Z_kl = A Z B``, a right perturbation of ``Z`` becomes ``Ad(B^-1)`` times itself on
``Z_kl``, so ``C_kl = Ad(B^-1) C Ad(B^-1)^T``.  A closure whose newer stamp the odometry has
not reached yet, or whose anchor a later keyframe could still change, waits in the queue;
each accepted odometry message lets through those it settles (:meth:`ClosureBook.drain`).

Clock epochs
------------
After a clock reset the same stamp can name places in two clock epochs.  Each stamp is
resolved to an epoch (:mod:`graph_slam_backend.backend.closures.clock_epochs`: ``t_j`` in the
current one, ``t_i`` in the newest epoch that holds it, possibly an older one, so a closure
back to a place stamped in the old clock may have ``t_i > t_j``); the order check compares
``(epoch, stamp)``, and ``k``, ``O(t_i)`` (``l``, ``O(t_j)``) are looked up in that epoch's
keyframes and odometry.  A closure queued ahead of the odometry in an epoch that ends (a
clock reset) before it was covered is rejected ``clock_reset``; one stamped in the clock
of a held reset waits for it.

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
``unknown_stamp`` (before the first odometry of every clock epoch that could hold it),
``clock_reset`` (see above), ``too_old`` (older than the kept history and not a keyframe
stamp: dropped by ``odometry_history_seconds`` / ``odometry_history_size``, or not kept
across a resume), ``in_gap`` (between two odometry messages more than
``max_interpolation_gap`` apart or across a trajectory break, or no keyframe in its
segment), ``future_stamp`` (more than ``closure_future_seconds`` ahead of the odometry;
nearer ones wait in the queue), ``queue_full``, ``self_loop``, the covariance
reasons of :func:`~graph_slam_backend.backend.measurements.checked_covariance` (the same
validator as odometry; ``all_zero`` gets ``loop_default_stddev`` by default), those of
:func:`~graph_slam_backend.noise.information.covariance_to_information` for a re-anchored
covariance that cannot be inverted, and ``inconsistent`` (the consistency gate, see
:mod:`.optimization`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_slam_backend.backend.closures.anchoring import (
    ANCHOR_HORIZON_NS,
    anchor_settled,
)
from graph_slam_backend.backend.closures.clock_epochs import epoch_spans, resolve_closure
from graph_slam_backend.backend.closures.stamp_resolver import Located, StampResolver, Unlocated
from graph_slam_backend.backend.counters import LOG, WarnOnce
from graph_slam_backend.backend.keyframe_store import renumbered
from graph_slam_backend.backend.measurements import (
    INTERNAL_POSE,
    checked_covariance,
    covariance_message,
    edge_information,
)
from graph_slam_backend.backend.odometry_history import StampOutOfRange, format_stamp
from graph_slam_backend.backend.results import ClosureOutcome, ClosureStatus
from graph_slam_backend.backend.shared_state import BackendPart, SharedState, nanoseconds_or_none
from graph_slam_backend.geometry import group
from graph_slam_backend.noise.information import InvalidCovarianceError
from graph_slam_backend.noise.propagation import (
    parent_to_body_covariance,
    propagate_covariance,
    stddev_covariance,
)
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.validation.covariance import (
    is_clearly_definite_3x3,
    is_clearly_definite_6x6,
)
from graph_slam_backend.validation.pose import check_pose7, stamp_reason
from graph_slam_backend.validation.reasons import Reason

__all__ = ["ClosureBook", "PendingClosure"]

#: The parameter behind each way the history can miss an old stamp.
_CAP_PARAMETERS = {"max_age": "odometry_history_seconds", "max_size": "odometry_history_size"}
#: Whether a re-anchored closure covariance surely converts (then converted at the flush).
_CLEARLY_DEFINITE = {2: is_clearly_definite_3x3, 3: is_clearly_definite_6x6}


@dataclass
class PendingClosure:
    """A validated loop closure, before it is re-anchored (waiting in the queue or not)."""

    stamp_i: int
    stamp_j: int
    measurement: np.ndarray  # internal pose (p,)
    cov_body: np.ndarray  # (d, d), body frame at t_j, ROS order
    defaulted: bool
    epoch_i: int | None = None  # clock epochs of the stamps (None: not resolved yet)
    epoch_j: int | None = None

    def to_json(self) -> dict[str, Any]:
        """Return the closure as a save keeps it (its epochs are resolved again on resume)."""
        return {"stamp_i": self.stamp_i, "stamp_j": self.stamp_j,
                "measurement": self.measurement.tolist(), "cov_body": self.cov_body.tolist(),
                "defaulted": self.defaulted}

    @classmethod
    def from_json(cls, c: dict[str, Any]) -> PendingClosure:
        """Return the closure :meth:`to_json` wrote."""
        return cls(int(c["stamp_i"]), int(c["stamp_j"]),
                   np.asarray(c["measurement"], dtype=float),
                   np.asarray(c["cov_body"], dtype=float), bool(c["defaulted"]))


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
    inverted
        ``{unverified closure edge: its inverted hypothesis}`` (:mod:`.closure_direction`).
    """

    def __init__(self, shared: SharedState) -> None:
        super().__init__(shared)
        self._warn_once = WarnOnce()
        self.queue: deque[PendingClosure] = deque()
        self.rejected: deque[tuple[int, int, str]] = deque(
            maxlen=shared.config.rejected_closures_kept)
        self.edge_stamps: dict[int, tuple[int, int]] = {}
        self.keys: set[tuple[int, int]] = set()
        self.unverified: set[int] = set()
        self.inverted: dict[int, np.ndarray] = {}
        self._resolver = StampResolver(self._store, self._history, shared.config)
        self.reconfigure(shared.config)

    def reconfigure(self, config: BackendConfig) -> None:
        """Take live parameter changes: default covariance, time limits, rejections kept."""
        super().reconfigure(config)
        self._default_cov = stddev_covariance(config.loop_default_stddev, self.dim)
        self._future_ns = nanoseconds_or_none(config.closure_future_seconds)
        self._max_gap_ns = nanoseconds_or_none(config.max_interpolation_gap)
        self._resolver.reconfigure(config)
        if self.rejected.maxlen != config.rejected_closures_kept:
            self.rejected = deque(self.rejected, maxlen=config.rejected_closures_kept)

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
            l_ = self._store.nearest(stamp_j, horizon=ANCHOR_HORIZON_NS)
            k = min(self._store.nearest(stamp_i), l_)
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
        if not self._waits(checked, odometry_stamp):
            return self.insert(checked)  # which checks the older stamp first
        early = self._early_stamp_problem(checked.stamp_i, checked.epoch_i)
        if early is not None:
            return self.reject(early[0], early[1], checked.stamp_i, checked.stamp_j)
        return self._enqueue(checked, odometry_stamp)

    def _waits(self, c: PendingClosure, odometry_stamp: int | None) -> bool:
        """Whether a resolved closure must wait: its newer stamp not covered, or not settled."""
        if c.epoch_j is None or odometry_stamp is None:
            return True
        current = self._current_epoch()
        return c.epoch_j > current or (c.epoch_j == current and (
            c.stamp_j > odometry_stamp
            or not anchor_settled(self._store, c.stamp_j, c.epoch_j, odometry_stamp)))

    # ----------------------------------------------------------------- clock epochs
    def _epoch_spans(self, held: bool = True) -> list:
        """Every epoch's stamp span (see :mod:`.clock_epochs`), a held reset's last."""
        return epoch_spans(
            self._store.epoch_spans(), self._history.epoch_spans(),
            self._history.held_reset if held else None,
        )

    def _current_epoch(self) -> int:
        """Return the number of the current clock epoch (a held reset not counted)."""
        return max(len(self._epoch_spans(held=False)) - 1, 0)

    def _resolve(self, ti: int, tj: int) -> tuple[int | None, int | None] | tuple[str, str]:
        """Resolve the clock epochs ``(e_i, e_j)`` of a closure's stamps, or ``(reason, text)``."""
        return resolve_closure(ti, tj, self._epoch_spans(), self._future_ns)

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
            return self.reject(stamp_reason(min(ti, tj)),
                               f"stamps ({format_stamp(ti)}, {format_stamp(tj)}) are not set")
        epochs = self._resolve(ti, tj)
        if isinstance(epochs[0], str):
            return self.reject(epochs[0], epochs[1], ti, tj)
        if (ti, tj) in self.keys:
            return self.reject(
                Reason.DUPLICATE,
                f"a closure between {format_stamp(ti)} and {format_stamp(tj)} was already received",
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
        cov = self._default_cov.copy() if block is None else parent_to_body_covariance(
            block, z, self.dim
        )
        return PendingClosure(ti, tj, z, cov, block is None, *epochs)

    def _enqueue(self, c: PendingClosure, odometry_stamp: int | None) -> ClosureOutcome:
        """Queue a closure ahead of the odometry, unless too far ahead or the queue is full."""
        if self._is_too_far_ahead(c.stamp_j, odometry_stamp):
            return self._reject_future(c, odometry_stamp, "the latest odometry")
        if len(self.queue) >= self.config.closure_queue_size:
            return self.reject(
                Reason.QUEUE_FULL,
                f"stamp_j {format_stamp(c.stamp_j)} is ahead of the odometry and the queue holds "
                f"{len(self.queue)} closures",
                c.stamp_i, c.stamp_j,
            )
        self.queue.append(c)
        self.keys.add((c.stamp_i, c.stamp_j))
        self._counters.count("closures_queued")
        return ClosureOutcome(ClosureStatus.QUEUED)

    def _reject_future(self, c: PendingClosure, odometry_stamp: int | None,
                       what: str) -> ClosureOutcome:
        """Reject a closure too far ahead of the odometry (``what``: how to name it)."""
        return self.reject(
            Reason.FUTURE_STAMP,
            f"stamp_j {format_stamp(c.stamp_j)} is more than closure_future_seconds "
            f"({self.config.closure_future_seconds} s) ahead of {what} "
            f"({format_stamp(odometry_stamp)})",
            c.stamp_i, c.stamp_j,
        )

    def _is_too_far_ahead(self, stamp_j: int, odometry_stamp: int | None) -> bool:
        """Whether ``stamp_j`` is beyond ``closure_future_seconds`` past the odometry."""
        if self._future_ns is None or odometry_stamp is None:
            return False
        return stamp_j - odometry_stamp > self._future_ns

    def _early_stamp_problem(self, ti: int, epoch_i: int | None) -> tuple[str, str] | None:
        """Reject the older stamp before queueing if it can already never be resolved."""
        try:
            self._resolver.check_age(ti, epoch_i)
        except Unlocated as why:
            return Reason.TOO_OLD, self._too_old_message(ti, why.oldest)
        return None

    def _too_old_message(self, stamp: int, oldest: int | None) -> str:
        """Why the history cannot resolve ``stamp`` (older than it), naming the parameter."""
        cap = self._history.eviction_cap(stamp)
        kept = "no odometry" if oldest is None else f"the odometry from {format_stamp(oldest)}"
        head = f"stamp {format_stamp(stamp)} is not a keyframe stamp and {kept} is kept"
        if cap in _CAP_PARAMETERS:
            name = _CAP_PARAMETERS[cap]
            return f"{head}: dropped by the cap {name} ({getattr(self.config, name)})"
        return (
            f"{head}: the odometry history is not saved, so stamps before a resume resolve "
            "only at keyframe stamps"
        )

    # ----------------------------------------------------------------- into the graph
    def _located(self, stamp: int, epoch: int, horizon: int | None = None,
                 check_age: bool = True) -> Located | Unlocated:
        """:meth:`StampResolver.locate`, the reason returned instead of raised."""
        try:
            return self._resolver.locate(stamp, epoch, horizon, check_age)
        except Unlocated as why:
            return why

    def _anchors(self, c: PendingClosure) -> tuple[Located, Located] | ClosureOutcome:
        """Both stamps located, or the rejection of the first check that fails.

        The checks report in this order: the older stamp's age, both stamps' keyframes (the
        newer first), the self loop, both odometry poses.
        """
        i = self._located(c.stamp_i, c.epoch_i)
        j = self._located(c.stamp_j, c.epoch_j, ANCHOR_HORIZON_NS, check_age=False)
        if isinstance(i, Unlocated) and i.stage == Unlocated.TOO_OLD:
            return self.reject(Reason.TOO_OLD, self._too_old_message(c.stamp_i, i.oldest),
                               c.stamp_i, c.stamp_j)
        if any(isinstance(s, Unlocated) and s.stage == Unlocated.NO_KEYFRAME for s in (j, i)):
            return self.reject(
                Reason.IN_GAP,
                f"closure ({format_stamp(c.stamp_i)}, {format_stamp(c.stamp_j)}): no keyframe "
                "in the trajectory segment of a stamp (it lies before a break's first keyframe)",
                c.stamp_i, c.stamp_j,
            )
        k, l_ = i.keyframe, j.keyframe
        if k >= l_:
            return self.reject(
                Reason.SELF_LOOP,
                f"both stamps ({format_stamp(c.stamp_i)}, {format_stamp(c.stamp_j)}) are nearest "
                f"to keyframe {min(k, l_)}",
            )
        for s in (i, j):
            if isinstance(s, Unlocated):
                return self._unresolved(c, s.cause)
        return i, j

    def _unresolved(self, c: PendingClosure, exc: StampOutOfRange) -> ClosureOutcome:
        """Reject a closure whose stamp the odometry history cannot resolve."""
        if exc.reason == "in_gap":
            why = (
                "the odometry is not interpolated across a trajectory break"
                if exc.across_break
                else f"longer than max_interpolation_gap ({self.config.max_interpolation_gap} s)"
            )
            return self.reject(
                Reason.IN_GAP,
                f"closure ({format_stamp(c.stamp_i)}, {format_stamp(c.stamp_j)}): {exc}, {why}",
                c.stamp_i, c.stamp_j,
            )
        if exc.reason in ("too_old", "empty"):  # 'empty': history lost at a resume
            return self.reject(
                Reason.TOO_OLD, self._too_old_message(exc.stamp or c.stamp_i,
                                                      self._history.oldest_stamp),
                c.stamp_i, c.stamp_j,
            )
        return self.reject(exc.reason, str(exc), c.stamp_i, c.stamp_j)

    def insert(self, c: PendingClosure) -> ClosureOutcome:
        """Re-anchor a validated, resolved closure (its epochs set) between keyframes; add it."""
        store = self._store
        if not store.size:
            return self.reject(Reason.UNKNOWN_STAMP, "no odometry received yet")
        anchors = self._anchors(c)
        if isinstance(anchors, ClosureOutcome):
            return anchors
        (k, o_i), (l_, o_j) = ((a.keyframe, a.pose) for a in anchors)
        g = group(self.dim)
        # both re-anchorings in one call (the same arithmetic row by row)
        a, b_inv = g.between(store.odometry.view()[[k, l_]], np.array([o_i, o_j]))
        m = np.array([c.measurement, g.inverse(c.measurement)])  # as sent, and inverted
        z_kl, z_inverted = g.compose(g.compose(a[None], m), g.inverse(b_inv)[None])
        cov_kl = propagate_covariance(c.cov_body, g.adjoint(b_inv))
        if _CLEARLY_DEFINITE[self.dim](cov_kl.tolist()):
            # surely invertible: converted at the flush, in one batch with the others
            edge = store.add_loop_closure(k, l_, z_kl, None, cov_kl)
        else:
            try:
                info = self._information(cov_kl)
            except InvalidCovarianceError as exc:
                return self.reject(exc.reason, str(exc), c.stamp_i, c.stamp_j)
            edge = store.add_loop_closure(k, l_, z_kl, info)
        self.edge_stamps[edge] = (c.stamp_i, c.stamp_j)
        self.keys.add((c.stamp_i, c.stamp_j))
        self.unverified.add(edge)
        self.inverted[edge] = z_inverted
        self._counters.count("closures_accepted")
        if c.defaulted:
            self._counters.count("closures_default_covariance")
        return ClosureOutcome(ClosureStatus.ACCEPTED, None, edge, (k, l_))

    def _information(self, cov_kl: np.ndarray) -> np.ndarray:
        """Information of a re-anchored closure covariance (raises InvalidCovarianceError)."""
        return edge_information(cov_kl, self.dim, self._limits, "loop closure covariance")

    def drain(self, stamp: int, final: bool = False) -> int:
        """Insert the waiting closures whose newer stamp the odometry now covers and anchors.

        ``final`` (the end of a replay): those covered but not settled
        (:mod:`.closure_anchoring`) too, on the keyframes there are.

        A closure queued in a clock epoch that has ended since (the clock was reset before
        the odometry reached its newer stamp) can never be covered: it is rejected
        ``clock_reset``.  One that waited for a held clock reset that was contradicted, or
        restored from a save, is resolved again.
        """
        added = 0
        keep: deque[PendingClosure] = deque()
        current = self._current_epoch()
        for c in list(self.queue):
            self.keys.discard((c.stamp_i, c.stamp_j))
            if c.epoch_j is None or c.epoch_j > current:
                epochs = self._resolve(c.stamp_i, c.stamp_j)
                if isinstance(epochs[0], str):
                    self.reject(epochs[0], epochs[1], c.stamp_i, c.stamp_j)
                    continue
                c.epoch_i, c.epoch_j = epochs
            if c.epoch_j is not None and c.epoch_j < current:
                span = self._epoch_spans(held=False)[c.epoch_j]
                if span is None or c.stamp_j > span[1]:
                    self._reject_reset(c)
                    continue
            elif c.epoch_j is None or c.epoch_j > current or c.stamp_j > stamp or not (
                    final or anchor_settled(self._store, c.stamp_j, c.epoch_j, stamp)):
                if self._is_too_far_ahead(c.stamp_j, stamp):
                    self._reject_future(c, stamp, "the odometry")  # queued before any odometry
                    continue
                keep.append(c)
                self.keys.add((c.stamp_i, c.stamp_j))
                continue
            added += self.insert(c).accepted
        self.queue = keep
        return added

    def _reject_reset(self, c: PendingClosure) -> ClosureOutcome:
        """Reject a queued closure whose clock epoch ended before its newer stamp."""
        return self.reject(
            Reason.CLOCK_RESET,
            f"closure ({format_stamp(c.stamp_i)}, {format_stamp(c.stamp_j)}) waited for the "
            f"odometry of clock epoch {c.epoch_j}, but the clock was reset before it got there",
            c.stamp_i, c.stamp_j,
        )

    # ----------------------------------------------------------------- edge removal
    def state(self) -> dict[str, Any]:
        """Return what a save keeps of the book (JSON-ready); :meth:`restore` takes it back.

        The stamps of the closures in the graph, those the gate has not judged yet, and the
        closures waiting in the queue.
        """
        return {
            "closure_stamps": [
                [edge, ti, tj] for edge, (ti, tj) in sorted(self.edge_stamps.items())
            ],
            "unverified_closures": sorted(self.unverified),
            "pending_closures": [c.to_json() for c in self.queue],
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Take :meth:`state` back (saves from before a field existed lack it)."""
        self.edge_stamps = {
            int(e): (int(ti), int(tj)) for e, ti, tj in state.get("closure_stamps", [])
        }
        self.keys = set(self.edge_stamps.values())
        self.unverified = {int(e) for e in state.get("unverified_closures", [])}
        for c in state["pending_closures"]:
            pending = PendingClosure.from_json(c)
            self.queue.append(pending)
            self.keys.add((pending.stamp_i, pending.stamp_j))

    def forget_edges(self, removed: np.ndarray) -> None:
        """Drop removed closure edges (sorted, unique) and renumber the remaining ones.

        Their stamp pairs stay in :attr:`keys`: a closure removed by the gate is a duplicate
        if it comes again.
        """
        gone = set(removed.tolist())
        kept = [e for e in self.edge_stamps if e not in gone]
        new = renumbered(np.asarray(kept, dtype=np.int64), removed).tolist()
        self.edge_stamps = {n: self.edge_stamps[o] for o, n in zip(kept, new, strict=True)}
        still = [e for e in self.unverified if e not in gone]
        moved = dict(zip(still, renumbered(np.array(still, int), removed).tolist(), strict=True))
        self.unverified = set(moved.values())
        self.inverted = {moved[o]: z for o, z in self.inverted.items() if o in moved}

    def judged(self, edges: np.ndarray) -> None:
        """Mark closure ``edges`` judged by the gate: they are no longer new."""
        self.unverified.difference_update(np.asarray(edges, np.int64).tolist())
        self.inverted = {e: z for e, z in self.inverted.items() if e in self.unverified}
