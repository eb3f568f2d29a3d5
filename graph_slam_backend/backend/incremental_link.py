"""The back-end's incremental smoother: what it has seen of the graph, and one run on it.

With ``optimizer: incremental`` (or ``auto`` with the compiled kernels in use) the timer's
optimizations run on a :class:`~graph_slam_backend.solver.incremental.IncrementalSmoother`
that lives as long as the back-end's generation.  The smoother holds the graph's first
``N`` poses and ``M`` edges in the graph's own order; :meth:`SmootherLink.job` (under the
back-end's lock) copies only what came since, and checks that what the smoother holds is
still the graph's prefix (same edges, same fixed poses): when not (a result that was not
applied after the gate removed closures, a load, a removal from elsewhere), the smoother
is rebuilt from the graph, and that run re-eliminates everything.

:func:`run_incremental` (outside the lock) adds the new data, runs one update (a tick) or
the refinement to batch precision (a full run: idle timer, ``~/optimize``, save), and gates
the new closures on the result: those off by more than ``loop_closure_max_error`` are
removed from the smoother (their poses re-eliminated, no graph copy, no run from scratch)
and the update is repeated, at most :data:`GATE_ROUNDS` times.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from graph_slam_backend.backend.outcomes import OptimizationStatus
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.consistency import GatedOptimizationResult
from graph_slam_backend.solver.incremental import (
    IncrementalSmoother,
    SmootherConfig,
    UpdateReport,
)
from graph_slam_backend.solver.kernel_dispatch import compiled
from graph_slam_backend.solver.linear_solvers import NotPositiveDefiniteError
from graph_slam_backend.solver.optimizer import gauge_fixed

__all__ = ["GATE_ROUNDS", "IncrementalJob", "SmootherLink", "incremental_in_use",
           "run_incremental"]

GATE_ROUNDS = 3
"""Most gate rounds (remove the closures that fail, update again) per run."""

CONFIRM_THRESHOLDS = (0.1, 0.01, 0.0)
"""Before a closure is rejected, updates with these fractions of ``relinearize_threshold``
(0: every pose) move the estimate closer to convergence; the closure is rejected only if it
still fails.  A tick's estimate after a long loop is not converged, and judged there, true
closures of city10000 were rejected."""


def incremental_in_use(optimizer: str, dim: int) -> bool:
    """Tell whether ``optimizer`` (``auto``, ``incremental``, ``batch``) means the smoother.

    ``auto`` takes it when the compiled kernels are in use, in 2D and 3D.  Without them its
    per-clique loops run as plain Python, correct but slower than the batch solver.
    Streamed a tick per 100 poses (``bench/bench_incremental.py``), it took 0.77 s on
    sphere2500 against 1.8 s with batch ticks, 2.3 s on city10000 against 6.5 s for a batch
    re-solve per tick.
    """
    if optimizer == "auto":
        return compiled() is not None
    return optimizer == "incremental"


@dataclass
class IncrementalJob:
    """What one run adds to the smoother (copies: the run needs no lock)."""

    smoother: IncrementalSmoother
    poses: np.ndarray
    fixed: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    measurements: np.ndarray
    information: np.ndarray
    kind: np.ndarray
    refine: bool
    new_closures: np.ndarray
    max_error: float


class SmootherLink:
    """The smoother of one back-end generation and the prefix of the graph it holds."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.smoother: IncrementalSmoother | None = None
        self.rebuilds = 0

    def drop(self) -> None:
        """Forget the smoother (the next job rebuilds it from the graph)."""
        self.smoother = None

    def _holds_prefix(self, graph: PoseGraph, fixed: np.ndarray) -> bool:
        sm = self.smoother
        if (sm is None or sm.failed or sm.num_poses > graph.num_poses
                or sm.num_edges > graph.num_edges):
            return False
        n, m = sm.num_poses, sm.num_edges
        return (np.array_equal(sm.graph.edge_i, graph.edge_i[:m])
                and np.array_equal(sm.graph.edge_j, graph.edge_j[:m])
                and np.array_equal(sm.fixed, fixed[:n]))

    def job(self, graph: PoseGraph, config: SmootherConfig, refine: bool,
            new_closures: np.ndarray, max_error: float) -> IncrementalJob:
        """Copy what the smoother has not seen (call under the back-end's lock)."""
        fixed = gauge_fixed(graph)
        if not self._holds_prefix(graph, fixed):
            self.smoother = IncrementalSmoother(self.dim, config)
            self.rebuilds += 1
        sm = self.smoother
        sm.config = config
        n, m = sm.num_poses, sm.num_edges
        return IncrementalJob(
            smoother=sm, poses=graph.poses[n:].copy(), fixed=fixed[n:].copy(),
            edge_i=graph.edge_i[m:].copy(), edge_j=graph.edge_j[m:].copy(),
            measurements=graph.measurements[m:].copy(),
            information=graph.information[m:].copy(), kind=graph.edge_kind[m:].copy(),
            refine=refine, new_closures=np.asarray(new_closures, np.int64).copy(),
            max_error=float(max_error))


def _result(job: IncrementalJob, chi2_initial: float, history: list[float], rounds: int,
            time_s: float, rejected: list[int], distances: list[float]
            ) -> GatedOptimizationResult:
    """Return the run's result; the last of ``history`` is the chi2 at the estimate now."""
    sm = job.smoother
    poses = sm.estimate()
    chi2_final = history[-1]
    order = np.argsort(np.asarray(rejected, np.int64))
    return GatedOptimizationResult(
        poses=poses, status=OptimizationStatus.CONVERGED,
        message="refined" if job.refine else "incremental update",
        iterations=rounds, chi2_initial=chi2_initial, chi2_final=chi2_final,
        chi2_history=history, time_s=time_s, initialization="none", algorithm="gn",
        linear_solver="bayes_tree", checked_edges=job.new_closures,
        rejected_edges=np.asarray(rejected, np.int64)[order],
        rejected_distances=np.asarray(distances, float)[order],
        gate_solves=0, last_marginal=sm.last_marginal())


def _distances(sm: IncrementalSmoother, local: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.sqrt(np.maximum(sm.squared_errors(sm.estimate(), local), 0.0))
    return np.where(np.isfinite(d), d, np.inf)


def _gate(job: IncrementalJob, removed: list[int], distances: list[float],
          report: UpdateReport) -> bool:
    """Remove the new closures off by more than ``max_error``; tell whether any was.

    Failing closures are first re-judged after the confirming updates of
    :data:`CONFIRM_THRESHOLDS` (each counted in ``report``).
    """
    sm = job.smoother
    candidates = np.setdiff1d(job.new_closures, np.asarray(removed, np.int64))
    if not (0.0 < job.max_error < math.inf and candidates.size):
        return False
    # graph numbering -> the smoother's, which has the closures removed so far taken out
    shift = np.searchsorted(np.sort(np.asarray(removed, np.int64)), candidates)
    local = candidates - shift
    d = _distances(sm, local)
    for fraction in () if job.refine else CONFIRM_THRESHOLDS:
        if not (d > job.max_error).any():
            return False
        confirm = sm.update(fraction * sm.config.relinearize_threshold)
        report.rounds += confirm.rounds
        report.chi2_history += confirm.chi2_history
        d = _distances(sm, local)
    bad = d > job.max_error
    if not bad.any():
        return False
    sm.remove_edges(local[bad])
    removed.extend(candidates[bad].tolist())
    distances.extend(d[bad].tolist())
    return True


def run_incremental(job: IncrementalJob) -> GatedOptimizationResult:
    """Add the job's data to its smoother, update or refine, gate (module docstring).

    A smoother whose fronts stop being positive definite is reset from the graph's next
    job (:meth:`SmootherLink.job` sees that it does not hold the prefix), and the run
    reports ``failed`` so that the last good estimate stays.
    """
    sm = job.smoother
    sm.add_poses(job.poses, job.fixed)
    sm.add_edges(job.edge_i, job.edge_j, job.measurements, job.information, job.kind)
    # an update's first chi2 is taken before it changes anything; a refinement's is not
    chi2_initial = sm.cost() if job.refine else math.nan
    step = sm.refine if job.refine else sm.update
    removed: list[int] = []
    distances: list[float] = []
    start = time.perf_counter()
    try:
        first = step()
        if not job.refine:
            chi2_initial = first.chi2_history[0]
        total = UpdateReport(rounds=first.rounds, chi2_history=list(first.chi2_history))
        for _ in range(GATE_ROUNDS):
            if not _gate(job, removed, distances, total):
                break
            again = step()
            total.rounds += again.rounds
            total.chi2_history += again.chi2_history
    except NotPositiveDefiniteError as exc:
        sm.failed = True  # rebuilt from the graph by the next job
        return GatedOptimizationResult(
            poses=sm.estimate(), status=OptimizationStatus.FAILED,
            message=f"incremental update failed: {exc}", iterations=0,
            chi2_initial=chi2_initial, chi2_final=math.nan)
    return _result(job, chi2_initial, total.chi2_history, total.rounds,
                   time.perf_counter() - start, removed, distances)
