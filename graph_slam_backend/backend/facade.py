"""The graph SLAM back-end: odometry and loop closures in, an optimized pose graph out.

ROS-free (numpy only): the same :class:`Backend` serves the live rclpy node and offline bag
replay.  Inputs and outputs are numpy arrays and integer nanosecond stamps.

:class:`Backend` is a facade over one module per concept; each module's docstring holds the
part of the design it implements:

* :mod:`.intake`: the odometry path (checks, covariance, keyframe decisions, the
  covariance frames of odometry, the odometry rejection reasons, restart after a resume);
* :mod:`.keyframe_store`: keyframe stamps, odometry poses and edges, the pose graph, the
  pending keyframes and their explicit flush into the graph;
* :mod:`.closures`: the loop closure path (checks, the waiting queue, re-anchoring
  ``Z_kl = inv(O_k) O(t_i) * Z * inv(O(t_j)) O_l`` onto keyframes, duplicates, the closure
  rejection reasons);
* :mod:`.measurements`: the covariance validation both paths share, internal poses, and
  the one conversion of a covariance into edge information;
* :mod:`.optimization`: snapshot / :func:`run_optimization` / apply (the thread split),
  result faults, robust kernels, the consistency gate and its edge removals;
* :mod:`.outputs`: map -> odom, the corrected pose and its covariance, marker segments;
* :mod:`.persistence`: save / load (g2o file, JSON sidecar, previous pair);
* :mod:`.outcomes`: the result types and their status enums; :mod:`.counters`: counters
  and the back-end's logger.

Rejected input (bad stamps, frames, poses or covariances) never changes the graph or the
estimate; each rejection logs a warning naming the reason and increments the counter
``odometry_rejected_<reason>`` / ``closures_rejected_<reason>`` (:attr:`Backend.counters`;
``OdometryOutcome.reason`` / ``ClosureOutcome.reason``, with ``detail`` for pose problems).
The reasons are :class:`~graph_slam_backend.validation.reasons.Reason` values.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import graph_slam_backend.backend.persistence as persistence
from graph_slam_backend.backend.closures.anchoring import ClosureArrivals
from graph_slam_backend.backend.closures.book import ClosureBook
from graph_slam_backend.backend.closures.in_runs import closure_arrivals
from graph_slam_backend.backend.counters import Counters
from graph_slam_backend.backend.odometry.run_intake import BatchedOdometryIntake, OdometryBatch
from graph_slam_backend.backend.optimization.cycle import OptimizationCycle, run_optimization
from graph_slam_backend.backend.outputs import PublishedQuantities
from graph_slam_backend.backend.results import (
    ClosureOutcome,
    CorrectedPose,
    GraphSegments,
    OdometryOutcome,
    OptimizationSnapshot,
    OptimizationSummary,
)
from graph_slam_backend.backend.shared_state import SharedState
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.params import live_config
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.solver.optimizer import OptimizationResult, SolverConfig

__all__ = ["Backend", "run_optimization"]


class Backend:
    """Keyframing, loop-closure re-anchoring and optimization bookkeeping (ROS-free).

    Not thread-safe by itself: the caller serializes calls (one lock), except
    :func:`run_optimization`, which runs on a snapshot without touching the back-end.

    Parameters
    ----------
    config
        Validated configuration.
    """

    def __init__(self, config: BackendConfig | None = None) -> None:
        self.config = config or BackendConfig()
        self.dim = self.config.dim
        self._generation = 0
        self._counters = Counters()
        self._init_state()

    # ----------------------------------------------------------------- state
    def _init_state(self) -> None:
        """Fresh parts (everything but the configuration, counters and generation)."""
        shared = SharedState.fresh(self.config, self._counters)
        self._keyframes = shared.keyframes
        self._intake = BatchedOdometryIntake(shared)
        self._closures = ClosureBook(shared)
        self._optimization = OptimizationCycle(shared, self._closures, self._generation)
        self._outputs = PublishedQuantities(self._keyframes, self._intake, self._closures)

    def apply_config(self, config: BackendConfig) -> set[str]:
        """Take a new configuration at once, keeping the graph, odometry, queues and counters.

        Only live fields may differ (:mod:`.live_config`: the table's ``read_only`` fields,
        frames, ``mode``, ... need a new back-end); the parts re-derive what they cached.

        Returns
        -------
        set of str
            The names of the fields that changed.

        Raises
        ------
        ConfigError
            A read-only field differs; nothing is changed then.
        """
        changed = live_config.check_live_change(self.config, config)
        if changed:
            self.config = config
            self._keyframes.reconfigure(config)
            for part in (self._intake, self._closures, self._optimization):
                part.reconfigure(config)
        return changed

    def reset(self) -> None:
        """Forget the graph, odometry and queues; keep the configuration and counters."""
        self._counters.count("closures_dropped_on_reset", len(self._closures.queue))
        self._generation += 1
        self._init_state()

    @property
    def counters(self) -> dict[str, int]:
        """Named counters (a copy); rejections appear as ``*_rejected_<reason>``."""
        return self._counters.copy()

    # ----------------------------------------------------------------- odometry
    def count_rejected_odometry(self, reason: str, message: str = "",
                                detail: str | None = None) -> OdometryOutcome:
        """Record an odometry message rejected before it reached :meth:`add_odometry`.

        For callers that parse messages first (the node, bag replay: e.g. a message that
        ``msg_adapters`` refuses, ``reason='invalid_pose'``, ``detail=exc.reason``), so that
        :attr:`counters` account for every message received: counts ``odometry_received``
        and ``odometry_rejected_<reason>`` and logs the warning.  Nothing else changes.
        """
        return self._intake.count_rejected(reason, message, detail)

    def add_odometry(
        self,
        stamp_ns: int,
        pose7: Any,
        cov6: Any = None,
        frame_id: str | None = None,
        child_frame_id: str | None = None,
    ) -> OdometryOutcome:
        """Take one odometry message.

        Parameters
        ----------
        stamp_ns
            Message stamp (int nanoseconds); must be newer than the previous accepted one.
        pose7
            Pose of ``base_frame`` in ``odom_frame``: ``(x, y, z, qx, qy, qz, qw)``.
        cov6
            ROS 6x6 (or flat 36) covariance; meaning set by ``odometry_covariance``.
            ``None`` = unknown (as all-zero).  Ignored in ``fixed`` mode.
        frame_id, child_frame_id
            If given, checked against ``odom_frame`` / ``base_frame`` (``'bad_frame'``).

        Returns
        -------
        OdometryOutcome
        """
        outcome = self._intake.add(stamp_ns, pose7, cov6, frame_id, child_frame_id)
        if self._closures.queue and outcome.accepted:
            outcome.closures_added = self._closures.drain(self._intake.last_stamp)
        return outcome

    def add_odometry_batch(
        self,
        stamps_ns: Any,
        poses7: Any,
        covariances: Any = None,
        frame_ids: Sequence[str | None] | None = None,
        child_frame_ids: Sequence[str | None] | None = None,
    ) -> list[OdometryOutcome]:
        """Take many odometry messages, in order: exactly :meth:`add_odometry` on each in turn.

        Runs of messages on the common path are validated and chained vectorised; any other
        message (a rejection, a clamp, a fault, a restart, a waiting closure) goes through
        :meth:`add_odometry` (see :mod:`~graph_slam_backend.backend.odometry.run_intake`).

        Parameters
        ----------
        stamps_ns
            ``(N,)`` int stamps (ns).
        poses7
            ``(N, 7)`` poses, as :meth:`add_odometry`'s ``pose7``.
        covariances
            ``(N, 36)`` (or ``(N, 6, 6)``) ROS covariances; ``None``: all unknown.
        frame_ids, child_frame_ids
            Per message (``None`` entries or ``None``: not checked).

        Returns
        -------
        list of OdometryOutcome
            One per message.
        """
        return self.add_prepared_odometry(self.prepare_odometry_batch(
            stamps_ns, poses7, covariances, frame_ids, child_frame_ids))

    def prepare_odometry_batch(
        self,
        stamps_ns: Any,
        poses7: Any,
        covariances: Any = None,
        frame_ids: Sequence[str | None] | None = None,
        child_frame_ids: Sequence[str | None] | None = None,
    ) -> OdometryBatch:
        """Run the checks of :meth:`add_odometry_batch` that do not depend on the state.

        Arguments as :meth:`add_odometry_batch`.  A caller with many messages prepares them
        once and takes consecutive rows (:meth:`OdometryBatch.rows`) with
        :meth:`add_prepared_odometry` between its other events (loop closures, ticks),
        as long as the configuration does not change in between.
        """
        return self._intake.prepare(stamps_ns, poses7, covariances, frame_ids, child_frame_ids)

    def add_prepared_odometry(self, batch: OdometryBatch,
                              arrivals: ClosureArrivals | None = None) -> list[OdometryOutcome]:
        """:meth:`add_odometry_batch` of a batch from :meth:`prepare_odometry_batch`."""
        return self._intake.add_batch(
            batch, lambda i: self.add_odometry(*batch.message(i)),
            lambda: not self._closures.queue, arrivals,
        )

    def add_prepared_inputs(self, batch: OdometryBatch, closures: Sequence[tuple]) -> tuple[
            list[OdometryOutcome], list[ClosureOutcome]]:
        """Take odometry and closures (:func:`~.closure_batch.closure_arrivals`) in one call."""
        arrivals = closure_arrivals(self._closures, closures)
        return self.add_prepared_odometry(batch, arrivals), arrivals.outcomes

    # ----------------------------------------------------------------- loop closures
    def end_of_input(self) -> int:
        """No more odometry comes (a bag's end): insert the waiting closures it covers.

        On the keyframes there are (:mod:`.closure_anchoring`); returns how many.
        """
        last = self._intake.last_stamp
        return 0 if last is None else self._closures.drain(last, final=True)

    @property
    def pending_closures(self) -> int:
        """Closures waiting for odometry to cover their newer stamp."""
        return len(self._closures.queue)

    def count_rejected_closure(self, reason: str, message: str = "",
                               detail: str | None = None) -> ClosureOutcome:
        """Count a closure rejected before :meth:`add_loop_closure` (its reason's counter)."""
        return self._closures.count_rejected(reason, message, detail)

    def add_loop_closure(
        self,
        stamp_i_ns: int,
        stamp_j_ns: int,
        rel_pose7: Any,
        cov6: Any,
        frame_id: str | None = None,
    ) -> ClosureOutcome:
        """Take a loop closure between two stamps.

        Parameters
        ----------
        stamp_i_ns, stamp_j_ns
            Older and newer stamp (int nanoseconds), ``stamp_i_ns < stamp_j_ns``.
        rel_pose7
            Pose of the robot at ``t_j`` in the robot frame at ``t_i``,
            ``(x, y, z, qx, qy, qz, qw)``.
        cov6
            ROS 6x6 (or flat 36) covariance, along the axes of the robot frame at ``t_i``.
        frame_id
            If given, checked against ``base_frame`` (``'bad_frame'``).

        Returns
        -------
        ClosureOutcome
        """
        return self._closures.add(stamp_i_ns, stamp_j_ns, rel_pose7, cov6, frame_id,
                                  self._intake.last_stamp)

    # ----------------------------------------------------------------- optimization
    @property
    def needs_optimization(self) -> bool:
        """Whether the graph changed or the last applied tick fell short of convergence."""
        return self._optimization.needs_optimization

    def solver_config(self) -> SolverConfig:
        """Solver settings from the configuration: warm start, ``max_iterations``, kernels."""
        return self._optimization.solver_config()

    def prepare_optimization(self, full: bool = True) -> OptimizationSnapshot:
        """Copy what the solver needs (call under the caller's lock; O(graph size) copy).

        ``full=False`` (a timer tick): the per-tick limits ``tick_max_iterations`` and
        ``optimization_time_budget`` when the graph has new data, else a full run that
        refines the last tick's estimate (see :attr:`needs_optimization`).
        """
        return self._optimization.prepare(full)

    def apply_optimization(
        self, snapshot: OptimizationSnapshot, result: OptimizationResult
    ) -> OptimizationSummary:
        """Accept an optimization result computed on ``snapshot``.

        Faults never replace the last good estimate: a result whose status is not
        ``converged``, ``max_iterations`` or ``stopped`` (``'failed'``: singular or
        indefinite system, non-finite step, solver exception), with poses of the wrong
        shape, non-finite or (3D) non-unit (``'invalid'``), a non-finite chi2
        (``'invalid'``), or a chi2 above the initial one (``'diverged'``) is refused,
        counted (``optimizations_failed`` and ``optimization_fault_<status>``) and logged;
        ``summary.status`` / ``summary.message`` say why.  Either way
        :attr:`needs_optimization` stays false until the graph changes again (no busy retry
        of a failing problem).

        Consistency gate: the loop closures :func:`run_optimization` rejected
        (``result.rejected_edges``; the result is already the optimization without them)
        are removed from the graph, counted as ``closures_rejected_inconsistent`` and
        logged with their two stamps.  The remaining new closures are checked again at the
        result's poses; if one fails (a result that did not come from
        :func:`run_optimization`), the failing closures are removed, the pre-run estimate
        is kept (``status='inconsistent'``) and the graph is marked changed, so the next
        optimization runs without them.

        Otherwise the snapshot's keyframes take the new poses and keyframes added after the
        snapshot are re-based: ``X_m = X_new[n-1] * between(O_{n-1}, O_m)``.  A result from
        before a :meth:`reset`, older than one already applied, or from before closures
        were removed, is discarded (``status='stale'``).
        """
        return self._optimization.apply(snapshot, result)

    def optimize_now(self, full: bool = True) -> OptimizationSummary:
        """:meth:`prepare_optimization`, :func:`run_optimization`, :meth:`apply_optimization`."""
        snapshot = self.prepare_optimization(full)
        return self.apply_optimization(snapshot, run_optimization(snapshot))

    # ----------------------------------------------------------------- outputs
    @property
    def graph(self) -> PoseGraph:
        """The complete pose graph (keyframe ``k`` is pose/vertex ``k``); treat as read-only.

        Reading it flushes the pending keyframes into it (:meth:`KeyframeStore.flush
        <graph_slam_backend.backend.keyframe_store.KeyframeStore.flush>`, as every operation
        on the whole graph does): the graph object grows, what it represents does not.
        """
        return self._keyframes.flush()

    @property
    def num_keyframes(self) -> int:
        """Number of keyframes."""
        return self._keyframes.size

    @property
    def last_odometry_stamp(self) -> int | None:
        """Stamp of the latest accepted odometry message (ns)."""
        return self._intake.last_stamp

    def keyframe_stamps(self) -> np.ndarray:
        """Keyframe stamps, ``(N,)`` int64 nanoseconds (a copy)."""
        return self._keyframes.stamps.view().copy()

    def keyframe_poses(self) -> np.ndarray:
        """Optimized keyframe poses in the map frame, ``(N, 3|7)`` (a copy)."""
        return self._keyframes.flush().poses.copy()

    def keyframe_odometry_poses(self) -> np.ndarray:
        """Odometry poses of the keyframes (odom frame), ``(N, 3|7)`` (a copy)."""
        return self._keyframes.odometry.view().copy()

    def map_to_odom(self) -> np.ndarray:
        """``T_map_odom = X_last_keyframe * inv(O_last_keyframe)`` as ``(x, y, z, qx, qy, qz, qw)``.

        Identity before the first odometry message.
        """
        return self._outputs.map_to_odom()

    def corrected_pose(self) -> CorrectedPose | None:
        """Latest odometry pose mapped through :meth:`map_to_odom`, with its covariance.

        The covariance is the marginal covariance of the latest keyframe, carried to the
        latest message through the odometry since it
        (``Ad(D^-1) C_kf Ad(D^-1)^T + C_motion``, body frame; the motion term is omitted in
        ``fixed`` mode or when unknown), then expressed along the map axes, ROS ordered.

        Returns
        -------
        CorrectedPose or None
            ``None`` before the first odometry message.
        """
        return self._outputs.corrected_pose()

    def graph_segments(self) -> GraphSegments:
        """Keyframe positions and edges as segments (map frame), for markers."""
        return self._outputs.graph_segments()

    def rejected_closures(self) -> list[tuple[int, int, str]]:
        """Recent rejected closures as ``(keyframe_k, keyframe_l, reason)``."""
        return list(self._closures.rejected)

    def loop_closure_stamps(self) -> dict[int, tuple[int, int]]:
        """Return ``{edge index: (stamp_i_ns, stamp_j_ns)}`` of the loop closures, as received."""
        return dict(self._closures.edge_stamps)

    # ----------------------------------------------------------------- persistence
    @staticmethod
    def sidecar_path(path: str | os.PathLike) -> Path:
        """Where :meth:`save` puts the resume data next to the g2o file: ``<path>.json``."""
        return persistence.sidecar_path(path)

    @staticmethod
    def previous_path(path: str | os.PathLike) -> Path:
        """Where :meth:`save` keeps the previous g2o file: ``<path>.prev``."""
        return persistence.previous_path(path)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the graph as g2o at ``path`` and the resume data at :meth:`sidecar_path`.

        Both files are written atomically (:mod:`graph_slam_backend.io.atomic_file`), the
        g2o file first; the sidecar records the g2o file's SHA-256 so :meth:`load` detects a
        pair that does not belong together. Before the g2o file is replaced, the current one
        is kept as :meth:`previous_path` (a hard link): a crash between the two renames
        leaves the new g2o file beside the old sidecar, and :meth:`load` then resumes from
        the previous complete pair.

        Returns
        -------
        pathlib.Path
            The sidecar path.
        """
        return persistence.save(
            path, self.config, self._keyframes, self._intake, self._closures, self._counters
        )

    @classmethod
    def load(cls, path: str | os.PathLike, config: BackendConfig | None = None) -> Backend:
        """Resume from :meth:`save` output.

        The graph (poses, edges, fixed gauge), keyframe stamps and odometry poses, counters
        and waiting closures are restored; the odometry history is not (closures older than
        the resume resolve only at exact keyframe stamps).  ``config.resume_odometry``:

        * ``continue``: the odometry continues in the saved odom frame; the next message
          (newer than the saved last one) links to the last keyframe through it, exactly
          as if the run had not stopped.
        * ``restart``: the odometry frame restarted; the first message is taken to be at the
          last keyframe (motion between the last keyframe and the restart is lost).

        Raises
        ------
        ValueError
            Missing/foreign sidecar, mode mismatch, or a g2o file that does not match it.
        """
        config = config or BackendConfig()
        graph, _, state = persistence.read_saved(path, config)
        backend = cls(config)
        persistence.restore(
            graph, state, backend._keyframes, backend._intake, backend._closures,
            backend._counters,
        )
        return backend
