"""The driver of the back-end that the ROS node and bag replay share (ROS-free, no threads).

A :class:`Session` owns a :class:`~graph_slam_backend.backend.facade.Backend` and decides
what each event triggers:

* an odometry message (:meth:`Session.odometry`): the corrected pose / ``map->odom``
  outputs, and the path / markers too when it made a keyframe or let queued closures in;
* a loop closure (:meth:`Session.loop_closure`, ``header.frame_id`` holding ``t_i``):
  the path / markers once it is accepted or rejected (not while it is queued);
* a message refused before it reached the back-end (:meth:`Session.reject`,
  :meth:`Session.reject_error`): counted through the back-end's
  :meth:`~Backend.count_rejected_odometry` / :meth:`~Backend.count_rejected_closure`, so
  :attr:`Backend.counters` account for every message received, with one set of names:
  ``odometry_rejected_<reason>`` / ``closures_rejected_<reason>``,
  ``<reason>`` a :class:`~graph_slam_backend.validation.reasons.Reason`;
* a tick of the optimization timer (:meth:`Session.tick`): an optimization if the graph
  changed (:meth:`Session.prepare_optimization` / :meth:`Session.apply_optimization` for a
  solve off the caller's lock, :meth:`Session.optimize_now` synchronously).  Callers
  without a timer (replay) emulate it on their clock with :meth:`Session.timer_ticks`;
* messages lost on the way: reported by the middleware (:meth:`Session.messages_lost`:
  ``<odometry|closures>_lost_middleware``) or estimated from gaps in the odometry stamps
  (``odometry_stamp_gaps``, ``odometry_missing_estimate``; :mod:`.stamp_gaps`).

Outputs triggered by messages are coalesced: at most one publication per
:attr:`SessionConfig.publish_min_interval_s` and, with a measured publication time and
size, at most :attr:`SessionConfig.publish_max_duty` of the time and
:attr:`SessionConfig.publish_max_bytes_per_s`; an optimization, a reset or a resume makes
them due at once.  The caller asks :meth:`Session.outputs_due` /
:meth:`Session.wait_ns`, publishes what :meth:`Session.take_outputs` returns and reports
it with :meth:`Session.published`.

Time is integer nanoseconds from the caller (bag time for replay, a monotonic clock for
the node).  Not thread-safe: the caller serializes calls.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_slam_backend.backend import (
    Backend,
    ClosureOutcome,
    ClosureStatus,
    OdometryOutcome,
    OptimizationSnapshot,
    OptimizationSummary,
)
from graph_slam_backend.backend.odometry.planar_motion import PlanarMotionWatch
from graph_slam_backend.backend.odometry.stamp_gaps import StampGapCounter
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.message_errors import rejection_of
from graph_slam_backend.session.output_pacing import (
    PUBLISH_MIN_INTERVAL_S,
    Outputs,
    SessionConfig,
)
from graph_slam_backend.session.pose_stream import CorrectedPoseStream
from graph_slam_backend.session.run_times import RunTimes
from graph_slam_backend.validation.reasons import Reason

__all__ = [
    "LOOP_CLOSURE",
    "ODOMETRY",
    "PUBLISH_MIN_INTERVAL_S",
    "Outputs",
    "PreparedOptimization",
    "Session",
    "SessionConfig",
    "StaleOptimization",
    "rejection_of",
]

#: Input roles (topic names in the node's interface, prefixes of the message counters).
ODOMETRY = "odometry"
LOOP_CLOSURE = "loop_closure"

_NS = 1_000_000_000


@dataclass(frozen=True)
class PreparedOptimization:
    """An optimization to run off the lock: the snapshot and the back-end it came from."""

    backend: Backend
    snapshot: OptimizationSnapshot
    began: float  # perf_counter() before the snapshot


class StaleOptimization(RuntimeError):
    """The back-end was replaced (reset, parameter change) while the solver ran."""


class Session:
    """Drives a back-end from messages and a clock (see the module docstring).

    Parameters
    ----------
    backend
        The back-end to drive (replace it with :meth:`replace_backend`).
    parse_frame_id_stamp
        Reads ``t_i`` from a loop closure's ``header.frame_id`` (integer nanoseconds;
        raises :class:`ValueError`): ``msg_adapters.parse_frame_id_stamp``.
    config
        Output pacing (default :class:`SessionConfig`).
    """

    def __init__(
        self,
        backend: Backend,
        parse_frame_id_stamp: Callable[[str], int],
        config: SessionConfig | None = None,
    ) -> None:
        self.config = config or SessionConfig()
        self._parse_stamp = parse_frame_id_stamp
        self._interval_ns = int(round(self.config.publish_min_interval_s * _NS))
        self._messages = {ODOMETRY: 0, LOOP_CLOSURE: 0}
        self._lost = {ODOMETRY: 0, LOOP_CLOSURE: 0}  # reported by the middleware
        self._set_aside = {ODOMETRY: 0, LOOP_CLOSURE: 0}  # received while paused
        self._aside_run = 0  # odometry set aside since the last one taken
        self._stamp_gaps = StampGapCounter()  # over the accepted odometry stamps
        self.run_times = RunTimes()  # wall time of each optimization, snapshot to applied
        self.last_summary: OptimizationSummary | None = None  # of the latest optimization
        self._odometry_refused = 0  # odometry refused since the last accepted one
        self._graph = self._pose = self._now = False
        self._optimize = False
        self._news = False
        self._next_publish: int | None = None  # pending outputs wait until then
        self._next_tick: int | None = None
        self.timer_ticks_seen = 0
        self.replace_backend(backend)

    # ----------------------------------------------------------------- back-end
    def replace_backend(self, backend: Backend) -> None:
        """Drive another back-end (a parameter change while the graph is empty).

        A running optimization's result is then refused (:class:`StaleOptimization`).
        """
        self.backend = backend
        cfg = backend.config
        self._planar = (PlanarMotionWatch(cfg.planar_z_tolerance, cfg.planar_tilt_tolerance,
                                          cfg.planar_z_drift)
                        if backend.dim == 2 else None)
        self._poses = CorrectedPoseStream(cfg.corrected_pose_max_rate)

    def apply_config(self, config: BackendConfig) -> set[str]:
        """Apply live parameter changes to the back-end and to the session's watches.

        Returns the changed fields; ``ConfigError`` for a read-only one (nothing changed).
        """
        changed = self.backend.apply_config(config)
        if self._planar is not None:
            self._planar.z_tolerance = float(config.planar_z_tolerance)
            self._planar.tilt_tolerance = float(config.planar_tilt_tolerance)
            self._planar.z_drift = float(config.planar_z_drift)
        self._poses.set_rate(config.corrected_pose_max_rate)
        return changed

    def reset(self, backend: Backend | None = None) -> None:
        """Handle ``~/reset``: drive ``backend`` (new parameters) or reset the current back-end.

        A reset clears the graph, the odometry and the queued closures (counters are kept).
        Either way the outputs are due at once.
        """
        if backend is not None:
            self.replace_backend(backend)
        else:
            self.backend.reset()
        self._stamp_gaps.restart()
        self._poses.restart()
        if self._planar is not None:
            self._planar.restart()
        self._odometry_refused = self._aside_run = 0
        self.request_outputs(now=True)

    # ----------------------------------------------------------------- inputs
    def odometry(self, stamp_ns: int, pose7: Any, cov6: Any = None, frame_id: str | None = None,
                 child_frame_id: str | None = None) -> OdometryOutcome:
        """One odometry message (arguments as :meth:`Backend.add_odometry`).

        The first one after messages set aside (:meth:`set_aside`) carries, with
        ``odometry_covariance: delta``, its covariance times the messages set aside plus
        one: the random-walk sum of the steps the back-end did not see (until one is
        taken or held: a rejected one leaves the scale to the next).
        """
        aside = self._aside_run
        if aside and cov6 is not None and self.backend.config.odometry_covariance == "delta":
            cov6 = np.asarray(cov6, dtype=float) * (aside + 1)
        outcome = self.backend.add_odometry(stamp_ns, pose7, cov6, frame_id, child_frame_id)
        if aside and (outcome.accepted or outcome.reason == Reason.HELD):
            self._aside_run = 0
        self.odometry_taken(stamp_ns, pose7, outcome)
        return outcome

    def odometry_taken(self, stamp_ns: int, pose7: Any, outcome: OdometryOutcome) -> None:
        """Count an odometry message the back-end took (or refused); mark its outputs."""
        self._messages[ODOMETRY] += 1
        if not outcome.accepted:
            self._odometry_refused += 1
            return
        # the messages refused since the last one arrived: no gap
        self._stamp_gaps.add(stamp_ns, arrived_between=self._odometry_refused)
        self._odometry_refused = 0
        if self._planar is not None:
            self._planar.add(stamp_ns, pose7)
        if self.config.outputs_on_input:
            graph = outcome.keyframe is not None or outcome.closures_added > 0
            per_message = self.config.pose_per_message
            self._mark(graph=graph, pose=not per_message)
            if per_message and self._poses.offer(stamp_ns, self.backend.corrected_pose):
                self._news = True

    def odometry_run_taken(self, stamps_ns: Any, poses7: Any, outcomes: Sequence[OdometryOutcome],
                           arrivals_ns: Sequence[int] | None = None,
                           closures: Sequence[tuple[int, ClosureOutcome, int]] = (),
                           ) -> list[tuple[int, Outputs]]:
        """:meth:`odometry_taken` on each of many messages in turn (the planar watch at once).

        With ``arrivals_ns`` (arrivals on the caller's clock), the outputs due after a message
        at its arrival are taken and counted as published then, with no build time: returns
        ``(message, outputs)`` of each.  ``closures``: ``(position, outcome, arrival)`` of the
        loop closures taken before message ``position``, counted and marked as by
        :meth:`loop_closure`, their due outputs returned as ``(-1 - c, outputs)`` (closure
        ``c``).  Not with per-message corrected poses (those read the back-end).
        """
        cfg = self.config
        if cfg.outputs_on_input and cfg.pose_per_message:
            raise ValueError("per-message corrected poses: take the messages with odometry()")
        accepted = [o.accepted for o in outcomes]
        self._messages[ODOMETRY] += len(accepted)
        self._messages[LOOP_CLOSURE] += len(closures)
        if self._planar is not None:
            self._planar.add_run(stamps_ns, poses7, accepted)
        gaps, refused, marks = self._stamp_gaps, self._odometry_refused, cfg.outputs_on_input
        graph, pose, now, due_at = self._graph, self._pose, self._now, self._next_publish
        publications, c = [], 0
        whole = all(accepted)  # the common case: the stamp gaps of the whole run at once
        if whole and accepted:
            gaps.add_run(stamps_ns, arrived_between=refused)
        for i in range(len(accepted) + 1):  # closures before message i, then message i
            while c < len(closures) and closures[c][0] <= i:
                if marks and not graph and closures[c][1].status != ClosureStatus.QUEUED:
                    graph = self._news = True
                if (graph or pose) and (now or due_at is None or closures[c][2] >= due_at):
                    publications.append((-1 - c, Outputs(graph, pose, self._poses.take())))
                    graph = pose = now = False
                    due_at = int(closures[c][2]) + self._interval_ns
                c += 1
            if i == len(accepted):
                break
            if accepted[i]:
                if not whole:
                    gaps.add(int(stamps_ns[i]), arrived_between=refused)
                refused = 0
                changed = outcomes[i].keyframe is not None or outcomes[i].closures_added > 0
                if marks and (not pose or (changed and not graph)):
                    graph, pose, self._news = graph or changed, True, True
            else:
                refused += 1
            if arrivals_ns is not None and (graph or pose) and (
                    now or due_at is None or arrivals_ns[i] >= due_at):
                publications.append((i, Outputs(graph, pose, self._poses.take())))
                graph = pose = now = False
                due_at = int(arrivals_ns[i]) + self._interval_ns
        self._odometry_refused = refused
        self._graph, self._pose, self._now, self._next_publish = graph, pose, now, due_at
        return publications

    def loop_closure(
        self, stamp_j_ns: int, frame_id: str, rel_pose7: Any, cov6: Any
    ) -> ClosureOutcome:
        """One loop closure message: ``t_j`` = its stamp, ``t_i`` from ``frame_id``.

        A ``frame_id`` that does not parse is ``closures_rejected_bad_frame_id_stamp``.
        """
        self._messages[LOOP_CLOSURE] += 1
        try:
            stamp_i = self._parse_stamp(frame_id)
        except ValueError as exc:
            return self.backend.count_rejected_closure(
                Reason.BAD_FRAME_ID_STAMP, f"header.frame_id: {exc}")
        outcome = self.backend.add_loop_closure(stamp_i, stamp_j_ns, rel_pose7, cov6)
        if outcome.status != ClosureStatus.QUEUED and self.config.outputs_on_input:
            self._mark(graph=True)  # accepted, or rejected: shown in the markers
        return outcome

    def reject(
        self, role: str, reason: Reason | str, message: str = "", detail: str | None = None
    ) -> OdometryOutcome | ClosureOutcome:
        """Count a message of ``role`` refused before it reached the back-end.

        ``role`` is :data:`ODOMETRY` or :data:`LOOP_CLOSURE`; the message counts as
        ``odometry_rejected_<reason>`` or ``closures_rejected_<reason>``, and the back-end logs
        the warning.
        """
        if role == ODOMETRY:
            self._messages[ODOMETRY] += 1
            self._odometry_refused += 1
            return self.backend.count_rejected_odometry(reason, message, detail)
        if role == LOOP_CLOSURE:
            self._messages[LOOP_CLOSURE] += 1
            return self.backend.count_rejected_closure(reason, message, detail)
        raise ValueError(f"role must be {ODOMETRY!r} or {LOOP_CLOSURE!r}, got {role!r}")

    def messages_lost(self, role: str, count: int) -> None:
        """Count ``count`` messages of ``role`` that the middleware reports lost.

        They never reached the session (an overflowed queue, a dropped sample): counted as
        ``odometry_lost_middleware`` / ``closures_lost_middleware``.
        """
        if role not in self._lost:
            raise ValueError(f"role must be {ODOMETRY!r} or {LOOP_CLOSURE!r}, got {role!r}")
        self._lost[role] += int(count)

    def set_aside(self, role: str) -> None:
        """Count a message of ``role`` received while the caller is paused (the node's ``~/pause``).

        It is not given to the back-end: nothing in the graph, the odometry or the queues
        changes.  Counted as ``odometry_paused`` / ``closures_paused``; a paused odometry
        message fills the stamp gap it leaves, as a refused one does (the pause is not
        counted as lost messages).
        """
        if role not in self._set_aside:
            raise ValueError(f"role must be {ODOMETRY!r} or {LOOP_CLOSURE!r}, got {role!r}")
        self._set_aside[role] += 1
        if role == ODOMETRY:
            self._odometry_refused += 1
            self._aside_run += 1

    def reject_error(
        self, role: str, exc: BaseException, undecodable: bool = False
    ) -> OdometryOutcome | ClosureOutcome:
        """Count a message whose reading raised ``exc`` (reason from :func:`rejection_of`)."""
        reason, detail = rejection_of(exc, undecodable)
        if reason == Reason.INTERNAL_ERROR:
            message = repr(exc)
        else:
            message = f"undecodable message: {exc}" if undecodable else str(exc)
        return self.reject(role, reason, message, detail)

    # ----------------------------------------------------------------- optimization
    def tick(self, now_ns: int) -> None:
        """Handle a tick of the optimization timer: optimize (soon) if the graph changed."""
        self.timer_ticks_seen += 1
        if not self._optimize:
            self._optimize = self._news = True

    def timer_ticks(self, now_ns: int) -> list[int]:
        """Emulate the optimization timer on the caller's clock: return the ticks due by ``now_ns``.

        The first call starts the timer (first tick one ``optimization_period`` later).
        The caller calls :meth:`tick` (and optimizes) for each returned time, in order.
        """
        if self._next_tick is not None and now_ns < self._next_tick:
            return []  # none due (most calls: one per message)
        period = max(1, int(round(self.backend.config.optimization_period * _NS)))
        if self._next_tick is None:
            self._next_tick = now_ns + period
        due = []
        while now_ns >= self._next_tick:
            due.append(self._next_tick)
            self._next_tick += period
        return due

    @property
    def optimization_requested(self) -> bool:
        """A timer tick asked for an optimization not yet prepared."""
        return self._optimize

    def optimization_due(self, force: bool = False) -> bool:
        """Whether an optimization should run now (``force``: ``~/optimize``, the end)."""
        return force or (self._optimize and self.backend.needs_optimization)

    def prepare_optimization(self, force: bool = False) -> PreparedOptimization | None:
        """Snapshot for a solve off the lock, or ``None`` when none is due.

        Clears the timer's request.  Run the solver on ``.snapshot``
        (:func:`~graph_slam_backend.backend.facade.run_optimization`), then
        :meth:`apply_optimization`.
        """
        due = self.optimization_due(force)
        self._optimize = False
        if not due:
            return None
        began = time.perf_counter()
        return PreparedOptimization(self.backend, self.backend.prepare_optimization(force),
                                    began)

    def apply_optimization(
        self, prepared: PreparedOptimization, result: Any
    ) -> OptimizationSummary:
        """Apply a solver result; the outputs are due at once.

        Raises
        ------
        StaleOptimization
            The back-end was replaced meanwhile (nothing applied).
        """
        self.request_outputs(now=True)
        if prepared.backend is not self.backend:
            raise StaleOptimization("the back-end was reset during the optimization")
        summary = self.backend.apply_optimization(prepared.snapshot, result)
        self.run_times.add(1e3 * (time.perf_counter() - prepared.began))
        self.last_summary = summary
        return summary

    def optimize_now(self, force: bool = False) -> OptimizationSummary | None:
        """Optimize synchronously if due (:meth:`optimization_due`); outputs due at once."""
        due = self.optimization_due(force)
        self._optimize = False
        if not due:
            return None
        began = time.perf_counter()
        summary = self.backend.optimize_now(force)
        self.run_times.add(1e3 * (time.perf_counter() - began))
        self.last_summary = summary
        self.request_outputs(now=True)
        return summary

    # ----------------------------------------------------------------- outputs
    def _mark(self, graph: bool = False, pose: bool = False) -> None:
        if (graph and not self._graph) or (pose and not self._pose):
            self._graph |= graph
            self._pose |= pose
            self._news = True

    def request_outputs(self, now: bool = True) -> None:
        """Make every output due (``now``: without waiting for the coalescing interval)."""
        if not (self._graph and self._pose and self._now >= now):
            self._graph = True
            self._pose = not self.config.pose_per_message
            self._now = self._now or now
            self._news = True

    def take_news(self) -> bool:
        """Whether something became due or was requested since the last call (wake-ups)."""
        news, self._news = self._news, False
        return news

    @property
    def pending(self) -> Outputs:
        """Outputs waiting to be published."""
        return Outputs(self._graph, self._pose)

    def outputs_due(self, now_ns: int) -> bool:
        """Whether pending outputs are due at ``now_ns`` (coalescing interval over)."""
        if not (self._graph or self._pose):
            return False
        return self._now or self._next_publish is None or now_ns >= self._next_publish

    def wait_ns(self, now_ns: int, optimization: bool = True) -> int | None:
        """Nanoseconds until something is due: 0 now, ``None`` when nothing is pending.

        Due: a requested optimization (not with ``optimization=False``: the outputs alone),
        or pending outputs whose interval is over.
        """
        if (optimization and self._optimize) or self.outputs_due(now_ns) or len(self._poses):
            return 0
        if self._graph or self._pose:
            return max(1, self._next_publish - now_ns)
        return None

    def take_outputs(self, now_ns: int | None = None) -> Outputs:
        """Take and clear the pending outputs: publish them, then call :meth:`published`.

        With ``now_ns``, the coalesced outputs only when due then (:meth:`outputs_due`);
        the queued per-message poses always.  Call :meth:`published` only when
        :attr:`Outputs.graph` or :attr:`Outputs.pose` was taken.
        """
        poses = self._poses.take()
        if now_ns is not None and not self.outputs_due(now_ns):
            return Outputs(poses=poses)
        out = Outputs(self._graph, self._pose, poses)
        self._graph = self._pose = self._now = False
        return out

    def published(self, began_ns: int, took_ns: int = 0, size_bytes: int = 0) -> None:
        """Record outputs published at ``began_ns`` that took ``took_ns`` to build and send.

        ``size_bytes``: what went on the wire; the next coalesced outputs wait for the
        interval, the duty and the byte rate of :class:`SessionConfig`, whichever is longest.
        """
        cfg = self.config
        spacing = max(self._interval_ns, int(took_ns / cfg.publish_max_duty),
                      int(size_bytes / cfg.publish_max_bytes_per_s * _NS))
        self._next_publish = began_ns + spacing

    # ----------------------------------------------------------------- counters
    def counters(self) -> dict[str, int]:
        """Every counter: the back-end's and the messages offered per input role.

        ``odometry_messages`` / ``loop_closure_messages``: every message offered (the
        back-end's ``*_received``); faults: ``*_rejected_<reason>``; messages that never
        arrived: ``*_lost_middleware`` (reported by the middleware) and
        ``odometry_stamp_gaps`` / ``odometry_missing_estimate`` (from the stamps); messages
        received while paused and not given to the back-end: ``odometry_paused`` /
        ``closures_paused`` (:meth:`set_aside`).
        """
        out = self.backend.counters
        out["odometry_messages"] = self._messages[ODOMETRY]
        out["loop_closure_messages"] = self._messages[LOOP_CLOSURE]
        out["odometry_lost_middleware"] = self._lost[ODOMETRY]
        out["closures_lost_middleware"] = self._lost[LOOP_CLOSURE]
        out["odometry_stamp_gaps"] = self._stamp_gaps.gaps
        out["odometry_missing_estimate"] = self._stamp_gaps.missing
        out["odometry_paused"] = self._set_aside[ODOMETRY]
        out["closures_paused"] = self._set_aside[LOOP_CLOSURE]
        out["odometry_out_of_plane"] = self._planar.out_of_plane if self._planar else 0
        if self.config.pose_per_message:
            out["corrected_pose_dropped"] = self._poses.dropped
        return out

    def stats(self) -> dict[str, Any]:
        """Return :meth:`counters` plus the graph size, as in ``~/stats`` and ``summary.json``.

        The size: ``keyframes``, ``edges``, ``pending_closures``, ``needs_optimization``;
        ``optimization_run_ms``: wall times (:class:`~.run_times.RunTimes`).
        """
        b = self.backend
        out: dict[str, Any] = self.counters()
        out.update(
            keyframes=b.num_keyframes,
            edges=b.graph.num_edges,
            pending_closures=b.pending_closures,
            needs_optimization=b.needs_optimization,
            optimization_run_ms=self.run_times.as_dict(),
        )
        return out
