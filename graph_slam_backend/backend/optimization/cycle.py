"""Optimization bookkeeping: snapshot, solve, check, apply; the consistency gate's removals.

Threads
-------
Optimization is split so that the solver can run outside the caller's lock:
:meth:`OptimizationCycle.prepare` (:meth:`Backend.prepare_optimization`: a cheap copy, under
the lock), :func:`run_optimization` (pure, no shared state), :meth:`OptimizationCycle.apply`
(:meth:`Backend.apply_optimization`, under the lock again).  :meth:`Backend.optimize_now`
runs all three.

Robustness
----------
* Robust kernels per edge kind (``loop_closure_kernel``, ``odometry_kernel``) go into
  :meth:`OptimizationCycle.solver_config`.
* Consistency gate (``loop_closure_max_error``, :mod:`graph_slam_backend.solver.consistency`):
  :func:`run_optimization` removes new closures whose Mahalanobis distance after the
  optimization exceeds the threshold and re-optimizes without them from the pre-run
  estimate; :meth:`OptimizationCycle.apply` takes them out of the graph
  (``closures_rejected_inconsistent``, logged with both stamps, shown in
  :meth:`Backend.graph_segments` as rejected).
* Solver faults never replace the last good estimate (:func:`result_fault`).
"""

from __future__ import annotations

import math

import numpy as np

from graph_slam_backend.backend.closures.book import ClosureBook
from graph_slam_backend.backend.closures.direction import DirectionCheck
from graph_slam_backend.backend.closures.retrial import HeldClosures, give_back
from graph_slam_backend.backend.counters import LOG
from graph_slam_backend.backend.odometry_history import format_stamp
from graph_slam_backend.backend.optimization.covariance_scale import CovarianceScale
from graph_slam_backend.backend.optimization.smoother_link import (
    SmootherLink,
    incremental_in_use,
    run_incremental,
)
from graph_slam_backend.backend.results import (
    ACCEPTED_STATUSES,
    OptimizationSnapshot,
    OptimizationStatus,
    OptimizationSummary,
)
from graph_slam_backend.backend.shared_state import BackendPart, SharedState
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.aliasing_guard import (
    RejectedClaims,
    aliased_closures,
    anchored_rejections,
    supported_closures,
)
from graph_slam_backend.solver.consistency import (
    edge_distances,
    gated_optimize,
    screen_closures,
)
from graph_slam_backend.solver.incremental import SmootherConfig
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.optimizer import OptimizationResult, SolverConfig
from graph_slam_backend.solver.tick_budget import TimeBudget
from graph_slam_backend.validation.reasons import Reason

__all__ = ["OptimizationCycle", "result_fault", "run_optimization"]

_MAX_QUAT_NORM_ERROR = 1e-3  # optimized 3D poses must have (nearly) unit quaternions
_DIVERGENCE_RTOL = 1e-6  # an optimization whose chi2 rose by more than this is refused


def run_optimization(
    snapshot: OptimizationSnapshot, solver_config: SolverConfig | None = None
) -> OptimizationResult:
    """Optimize a snapshot and gate its new loop closures (pure: touches nothing else).

    The snapshot's graph is optimized; if ``snapshot.max_error > 0``, the new closures
    (``snapshot.new_closures``) whose Mahalanobis distance after optimization exceeds it are
    dropped and the optimization is redone without them from the pre-run estimate (see
    :mod:`graph_slam_backend.solver.consistency`).  The snapshot's graph itself is not
    modified.  A solver exception becomes a ``'failed'`` result (logged), so a caller's
    optimization thread never dies of it.

    Parameters
    ----------
    snapshot
        From :meth:`Backend.prepare_optimization`.
    solver_config
        Overrides ``snapshot.solver_config`` (warm start, ``max_iterations``, kernels from
        the back-end configuration).

    Returns
    -------
    OptimizationResult
        A :class:`~graph_slam_backend.solver.consistency.GatedOptimizationResult`
        (``rejected_edges`` etc.), or a plain failed result on an exception.
    """
    config = solver_config or snapshot.solver_config
    graph = snapshot.graph
    if graph.num_poses == 0:
        return OptimizationResult(
            poses=graph.poses.copy(), status=OptimizationStatus.CONVERGED,
            message="empty graph", iterations=0, chi2_initial=0.0, chi2_final=0.0,
            chi2_history=[0.0],
        )
    try:
        if snapshot.incremental is not None:
            screened = screen_closures(graph, snapshot.new_closures, snapshot.max_error,
                                       snapshot.verify, snapshot.incremental.smoother)
            return run_incremental(snapshot.incremental, *screened)
        return gated_optimize(graph, config, snapshot.new_closures, snapshot.max_error,
                              snapshot.verify)
    except Exception as exc:  # a fault must not kill the caller's optimization thread
        LOG.exception("optimization raised %s", type(exc).__name__)
        return OptimizationResult(
            poses=graph.poses.copy(), status=OptimizationStatus.FAILED,
            message=f"solver raised {type(exc).__name__}: {exc}",
            iterations=0, chi2_initial=math.nan, chi2_final=math.nan,
        )


def result_fault(
    snapshot: OptimizationSnapshot, result: OptimizationResult, dim: int
) -> tuple[str, str] | None:
    """Why a result must not replace the estimate, as ``(status, message)``, or None.

    ``'failed'`` etc. (the solver's own status when not an accepted one), ``'invalid'``
    (poses of the wrong shape, non-finite, 3D quaternions off unit norm; non-finite or
    negative chi2) or ``'diverged'`` (chi2 rose).
    """
    n = snapshot.num_keyframes
    if result.status not in ACCEPTED_STATUSES:
        return result.status, result.message or "solver failed"
    invalid = OptimizationStatus.INVALID
    poses = np.asarray(result.poses, dtype=float)
    expected = (n, group(dim).POSE_SIZE)
    if poses.shape != expected:
        return invalid, f"poses have shape {poses.shape}, expected {expected}"
    if not np.isfinite(poses).all():
        return invalid, f"{int((~np.isfinite(poses)).any(axis=1).sum())} non-finite poses"
    if dim == 3 and n:
        error = float(np.abs(np.linalg.norm(poses[:, 3:], axis=1) - 1.0).max())
        if error > _MAX_QUAT_NORM_ERROR:
            return invalid, f"quaternion norms off 1 by up to {error:.3g}"
    chi2_initial, chi2_final = float(result.chi2_initial), float(result.chi2_final)
    if not math.isfinite(chi2_final):
        return invalid, f"chi2 is {chi2_final}"
    if chi2_final < 0.0:
        return invalid, f"chi2 is negative ({chi2_final:.6g}): an information matrix is indefinite"
    limit = chi2_initial + _DIVERGENCE_RTOL * abs(chi2_initial) + 1e-9
    if math.isfinite(chi2_initial) and chi2_final > limit:
        return OptimizationStatus.DIVERGED, (
            f"chi2 rose from {chi2_initial:.6g} to {chi2_final:.6g}"
        )
    return None


def _summary(snapshot: OptimizationSnapshot, result: OptimizationResult) -> OptimizationSummary:
    """Build the not-yet-accepted summary of a result."""
    return OptimizationSummary(
        accepted=False,
        status=result.status,
        keyframes=snapshot.num_keyframes,
        edges=snapshot.graph.num_edges,
        iterations=int(result.iterations),
        chi2_initial=float(result.chi2_initial),
        chi2_final=float(result.chi2_final),
        time_ms=1e3 * float(result.time_s),
        message=result.message,
    )


def _gate_rejections(
    snapshot: OptimizationSnapshot, result: OptimizationResult, poses: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Find the new closures to remove ``(edges, distances)`` and those of them found only now.

    The edges :func:`run_optimization` gated out (only new closures count, whatever else a
    result claims), plus the remaining new closures that fail the gate at the result's
    poses (``late``: a result that did not come from :func:`run_optimization`).
    """
    rejected = np.asarray(getattr(result, "rejected_edges", ()), dtype=np.int64).reshape(-1)
    distances = np.asarray(getattr(result, "rejected_distances", ()), dtype=float).reshape(-1)
    if distances.shape != rejected.shape:
        distances = np.full(rejected.shape, np.nan)
    mine = np.isin(rejected, snapshot.new_closures)
    rejected, distances = rejected[mine], distances[mine]
    candidates = np.setdiff1d(snapshot.new_closures, rejected)
    late = np.zeros(0, dtype=np.int64)
    if 0.0 < snapshot.max_error < math.inf and candidates.size:
        d = edge_distances(snapshot.graph, poses, candidates)
        late = candidates[d > snapshot.max_error]
        if late.size:
            rejected = np.concatenate([rejected, late])
            distances = np.concatenate([distances, d[d > snapshot.max_error]])
    return rejected, distances, late


class OptimizationCycle(BackendPart):
    """Which graph version was optimized, and what applying a result does to the back-end.

    Parameters
    ----------
    shared
        The back-end's shared state (configuration, keyframes, counters).
    closures
        The loop closures (the gate removes some).
    generation
        The back-end's generation (changes on reset / load): older snapshots are stale.
    """

    def __init__(self, shared: SharedState, closures: ClosureBook, generation: int) -> None:
        super().__init__(shared)
        self._closures = closures
        self.generation = generation
        self._optimized_version = 0  # the graph version the last applied result covers
        self._applied_version = 0  # snapshot version of the last applied result
        self._settled = True  # the last applied result converged, or was a full run
        lie = group(self.dim)
        self._rejected_claims = RejectedClaims(lie.POSE_SIZE)
        self._held = HeldClosures(lie.POSE_SIZE, lie.TANGENT_SIZE)  # aliased
        self._retry = HeldClosures(lie.POSE_SIZE, lie.TANGENT_SIZE)  # inconsistent
        self._retried_at = 1.0  # the covariance scale's sigma at the last prepare
        self._smoother = SmootherLink(self.dim)
        self._direction = DirectionCheck(self._counters)
        self.covariance_scale = CovarianceScale(self._counters)

    @property
    def needs_optimization(self) -> bool:
        """Whether the graph changed since the last applied result, or that one was a tick.

        A tick (:meth:`prepare` with ``full=False`` on a changed graph) stops at
        ``tick_max_iterations`` / ``optimization_time_budget``; unless it converged, the
        next optimization refines its estimate.
        """
        changed = self._store.version != self._optimized_version or not self._settled
        return changed and self._store.has_edges

    @property
    def has_new_data(self) -> bool:
        """Whether keyframes or edges came (or went) since the last applied result."""
        return self._store.version != self._optimized_version

    def solver_config(self, tick: bool = False, limited: bool = False) -> SolverConfig:
        """Solver settings from the configuration: warm start, iterations, kernels.

        ``tick``: a timer optimization on new data, which stops at
        ``tick_relative_tolerance``; ``limited`` adds the per-tick limits
        (``tick_max_iterations``, ``optimization_time_budget``, whose clock starts now).
        Otherwise ``max_iterations`` at the solver's own tolerance, no time limit.
        """
        cfg = self.config
        iterations = cfg.max_iterations
        if limited and cfg.tick_max_iterations > 0:
            iterations = min(iterations, cfg.tick_max_iterations)
        budget = cfg.optimization_time_budget
        tolerance = SolverConfig.relative_tolerance
        return SolverConfig(
            algorithm=cfg.solver_algorithm,
            max_iterations=iterations,
            relative_tolerance=max(tolerance, cfg.tick_relative_tolerance) if tick else tolerance,
            callback=TimeBudget(budget) if limited and math.isfinite(budget) else None,
            initialization="none",
            kernels=self.covariance_scale.kernels(RobustKernels(
                odometry=RobustKernel(cfg.odometry_kernel, cfg.odometry_kernel_width),
                loop_closure=RobustKernel(cfg.loop_closure_kernel, cfg.loop_closure_kernel_width),
            )),
        )

    @property
    def max_error(self) -> float:
        """The gate's threshold: ``loop_closure_max_error`` at the covariance scale."""
        return self.config.loop_closure_max_error * self.covariance_scale.sigma

    def prepare(self, full: bool = True) -> OptimizationSnapshot:
        """Copy what the solver needs (flushes pending keyframes).

        The snapshot's graph is a :meth:`~PoseGraph.frozen_copy`: its poses and fixed flags
        copied, the edge rows shared with the live graph (which only appends to them or
        removes into new buffers), so no edge is copied per tick.

        ``full=False`` (the timer): a tick when the graph has new data: it stops at
        ``tick_relative_tolerance``, and at the per-tick limits when the consistency gate
        has no new closure to judge (it judges at a converged estimate only); else a full
        run, which also refines the last tick's estimate (:meth:`solver_config`).
        """
        self.covariance_scale.enabled = self.config.loop_closure_covariance_scale == "auto"
        graph = self._store.flush()
        readmitted = np.concatenate([self._readmit_supported(graph), self._rejudge(graph)])
        if readmitted.size:
            graph = self._store.flush()
        self._screen_aliased(graph, readmitted)  # removes edges from ``graph`` itself
        # new closures are judged by the gate at a converged estimate only (judged after a
        # capped iteration, true closures were rejected on sphere2500): no limits then
        judging = 0.0 < self.config.loop_closure_max_error < math.inf and self._closures.unverified
        tick = not full and self.has_new_data
        new_closures = np.array(sorted(self._closures.unverified), dtype=np.int64)
        job = None
        if incremental_in_use(self.config.optimizer, self.dim):
            job = self._smoother.job(graph, self._smoother_config(), not tick, new_closures,
                                     self.max_error, self.config.loop_closure_verify)
        else:
            self._smoother.drop()
        return OptimizationSnapshot(
            graph=graph.frozen_copy(),
            solver_config=self.solver_config(tick, limited=tick and not judging),
            tick=tick,
            num_keyframes=graph.num_poses,
            version=self._store.version,
            generation=self.generation,
            new_closures=new_closures,
            max_error=self.max_error,
            verify=self.config.loop_closure_verify,
            incremental=job,
        )

    def _smoother_config(self) -> SmootherConfig:
        """Return the incremental optimizer's settings from the configuration.

        ``tick_max_iterations`` (when set) caps its rounds per update and
        ``optimization_time_budget`` their time, gate or not: the gate re-judges a failing
        closure after confirming updates (:mod:`.incremental_link`).
        """
        cfg = self.config
        return SmootherConfig(relinearize_threshold=cfg.relinearize_threshold,
                              max_rounds=cfg.tick_max_iterations or SmootherConfig.max_rounds,
                              time_budget=cfg.optimization_time_budget,
                              kernels=self.solver_config().kernels)

    def _screen_aliased(self, graph: PoseGraph, exempt: np.ndarray) -> None:
        """Remove the new closures that repeat a rejected claim (:mod:`.aliasing_guard`).

        ``exempt``: closures given back to the gate just now (:meth:`_readmit_supported`).
        """
        cfg = self.config
        window, max_error = cfg.loop_closure_group_window, self.max_error
        if not (window > 0 and 0.0 < max_error < math.inf and self._closures.unverified):
            return
        candidates = np.setdiff1d(np.array(sorted(self._closures.unverified), dtype=np.int64),
                                  exempt)
        edges, distances = aliased_closures(graph, candidates, self._rejected_claims, window,
                                            max_error, unjudged=exempt)
        if edges.size:
            stamps = [self._closures.edge_stamps.get(int(e), (-1, -1)) for e in edges]
            self._held.add(graph, edges, np.asarray(stamps, np.int64), distances)
            self._gate_out(edges, distances, max_error, accounted=False, reason=Reason.ALIASED)

    def _readmit_supported(self, graph: PoseGraph) -> np.ndarray:
        """Give the held aliased closures that accepted ones now support back to the gate.

        :func:`~.closure_retrial.give_back`; return their edges.
        """
        unjudged = np.array(sorted(self._closures.unverified), dtype=np.int64)
        supported = supported_closures(graph, self._held, self.config.loop_closure_group_window,
                                       self.max_error, unjudged)
        if not supported.any():
            return np.zeros(0, np.int64)
        return give_back(self._held.take(supported), Reason.ALIASED, "accepted closures now "
                         "support the place it claims", self._store, self._closures,
                         self._rejected_claims, self._counters)

    def _rejudge(self, graph: PoseGraph) -> np.ndarray:
        """Give the gate back the rejections a risen covariance scale would pass; edges."""
        sigma = self.covariance_scale.sigma
        rose, self._retried_at = sigma > self._retried_at, sigma
        if not (rose and self._retry.size):
            return np.zeros(0, np.int64)
        inside = np.maximum(self._retry.edge_i, self._retry.edge_j) < graph.num_poses
        return give_back(self._retry.take(inside & (self._retry.scores <= self.max_error)),
                         Reason.INCONSISTENT, f"the covariance scale rose to "
                         f"{self.covariance_scale.variance:.3g}", self._store, self._closures,
                         self._rejected_claims, self._counters)

    def _is_stale(self, snapshot: OptimizationSnapshot) -> bool:
        """From before a reset, older than a result already applied, or than a removal."""
        return (
            snapshot.generation != self.generation
            or snapshot.version < self._applied_version
            or snapshot.version < self._store.removal_version
        )

    def apply(
        self, snapshot: OptimizationSnapshot, result: OptimizationResult
    ) -> OptimizationSummary:
        """Accept a result computed on ``snapshot`` (see :meth:`Backend.apply_optimization`)."""
        summary = _summary(snapshot, result)
        if self._is_stale(snapshot):
            summary.status = OptimizationStatus.STALE
            LOG.info("optimization result discarded: the back-end changed meanwhile")
            return summary
        self._applied_version = snapshot.version
        self._optimized_version = snapshot.version
        self._settled = not snapshot.tick or (
            result.status == OptimizationStatus.CONVERGED
            and snapshot.solver_config.relative_tolerance <= SolverConfig.relative_tolerance)
        fault = result_fault(snapshot, result, self.dim)
        if fault is not None:
            summary.status, summary.message = fault
            self._counters.count("optimizations_failed")
            self._counters.count(f"optimization_fault_{summary.status}")
            LOG.warning(
                "optimization not applied (%s: %s); keeping the last good estimate",
                summary.status, summary.message,
            )
            return summary
        poses = np.asarray(result.poses, dtype=float)
        rejected, distances, late = _gate_rejections(snapshot, result, poses)
        if rejected.size:  # before the inverted hypotheses are dropped with the judged
            self._direction.check(snapshot.graph, poses, rejected, self._closures.inverted,
                                  self._closures.edge_stamps, snapshot.max_error)
        if not late.size:  # every new closure went through the gate
            self._closures.judged(snapshot.new_closures)
        if rejected.size:
            self._gate_out(rejected, distances, snapshot.max_error, accounted=not late.size,
                           version=snapshot.version)
            summary.closures_rejected = int(rejected.size)
        if late.size:
            summary.status = OptimizationStatus.INCONSISTENT
            summary.message = (
                f"{late.size} new loop closures contradict the result; removed them and kept "
                "the previous estimate"
            )
            LOG.warning("optimization not applied: %s", summary.message)
            return summary
        summary.edges = snapshot.graph.num_edges - int(rejected.size)
        summary.rebased = self._store.set_estimate(poses)
        if snapshot.new_closures.size:  # the closures just judged are in: measure again
            graph = self._store.flush()
            self.covariance_scale.update(graph, lambda: self._smoother.held_chi2(graph))
        marginal = getattr(result, "last_marginal", None)
        store = self._store
        store.marginal_hint = None if marginal is None else (
            (store.estimate_version, store.closure_version), snapshot.num_keyframes - 1,
            np.asarray(marginal, float))
        summary.accepted = True
        self._counters.count("optimizations")
        LOG.info(
            "optimized %d keyframes, %d edges: %d iterations, chi2 %.6g -> %.6g, %.1f ms (%s)%s%s",
            snapshot.num_keyframes, summary.edges, summary.iterations, summary.chi2_initial,
            summary.chi2_final, summary.time_ms, summary.status,
            f", {summary.rebased} newer keyframes re-based" if summary.rebased else "",
            f", {rejected.size} inconsistent loop closures removed" if rejected.size else "",
        )
        return summary

    def _gate_out(
        self,
        edges: np.ndarray,
        distances: np.ndarray,
        max_error: float,
        accounted: bool,
        version: int | None = None,
        reason: Reason = Reason.INCONSISTENT,
    ) -> None:
        """Remove closures the consistency gate (or the aliasing guard) rejected; count, log.

        ``accounted``: the result being applied (computed on graph ``version``) was computed
        without them, so their removal needs no new optimization.  The removed closures'
        claims are remembered for the aliasing guard.
        """
        order = np.argsort(edges)
        edges, distances = edges[order], distances[order]
        graph = self._store.flush()
        why = ("repeats a rejected closure's claim to {:.3g} standard deviations"
               if reason == Reason.ALIASED else
               "is {:.3g} standard deviations off after optimization")
        scale = self.covariance_scale
        scaled = "" if scale.variance == 1.0 else f" x {scale.sigma:.3g}: covariance scale " \
            f"{scale.variance:.3g}"
        for edge, d in zip(edges.tolist(), distances.tolist(), strict=True):
            ti, tj = self._closures.edge_stamps.get(edge, (-1, -1))
            k, l_ = int(graph.edge_i[edge]), int(graph.edge_j[edge])
            self._closures.rejected.append((k, l_, reason))
            self._counters.count(f"closures_rejected_{reason}")
            self._counters.values["closures_accepted"] -= 1
            LOG.warning(
                "loop closure rejected (%s): %s -> %s (keyframes %d -> %d) %s "
                "(loop_closure_max_error %.3g%s)", reason, format_stamp(ti), format_stamp(tj),
                k, l_, why.format(d), self.config.loop_closure_max_error, scaled)
        if reason == Reason.INCONSISTENT:  # re-decided if the covariance scale rises
            self._retry.add(graph, edges, [self._closures.edge_stamps.get(int(e), (-1, -1))
                                           for e in edges], distances)
        group_starts = reason == Reason.ALIASED or anchored_rejections(
            graph, edges, distances, self.config.loop_closure_group_window, max_error)
        self._rejected_claims.add(graph, edges[np.broadcast_to(group_starts, edges.shape)])
        unchanged = self._store.version == version
        self.remove_edges(edges)
        if accounted and unchanged:
            self._optimized_version = self._store.version

    def remove_edges(self, edges: np.ndarray) -> None:
        """Remove loop closure edges and renumber the bookkeeping that refers to edges."""
        edges = np.unique(np.asarray(edges, dtype=np.int64))
        self._store.remove_edges(edges)
        self._closures.forget_edges(edges)
