"""The back-end's incremental smoother: what it has seen of the graph, and one run on it.

With ``optimizer: incremental`` (or ``auto`` with the compiled kernels in use) the timer's
optimizations run on a :class:`~graph_slam_backend.solver.incremental.IncrementalSmoother`
that lives as long as the back-end's generation.  The smoother holds the graph's first
``N`` poses and ``M`` edges in the graph's own order; :meth:`SmootherLink.job` (under the
back-end's lock) copies only what came since, and checks that what the smoother holds is
still the graph's prefix (same edges, same fixed poses; without comparing the edges when
neither the graph nor the smoother rewrote one since the last job): when not (a result that was not
applied after the gate removed closures, a load, a removal from elsewhere), the smoother
is rebuilt from the graph, and that run re-eliminates everything.

:func:`run_incremental` (outside the lock) adds the new data but the closures the screen
rejected (:func:`~graph_slam_backend.solver.consistency.screen_closures`, on the graph,
before the run), runs one update (a tick) or the refinement to batch precision (a full
run: idle timer, ``~/optimize``, save), and gates the new closures on the result with the
decisions of :func:`~graph_slam_backend.solver.consistency.gated_optimize`: those off by
more than ``loop_closure_max_error`` (after confirming updates) are disabled in place
(:meth:`~graph_slam_backend.solver.incremental.IncrementalSmoother.set_enabled`: the
smoother keeps the graph's edge order), the smoother is updated without them (the
baseline) and their innovation is tested there
(:func:`~graph_slam_backend.solver.innovation.innovation_distances`, the pair covariances
from the smoother's tree, which factors that graph: :func:`_verify_distances`); those that
pass are enabled again and followed at full weight
first, the others are removed (their poses re-eliminated, no graph copy, no run from
scratch); the update is repeated, at most :data:`GATE_ROUNDS` times.
"""

from __future__ import annotations

import dataclasses
import math
import time
import weakref
from dataclasses import dataclass

import numpy as np

from graph_slam_backend.backend.results import OptimizationStatus
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.consistency import GatedOptimizationResult
from graph_slam_backend.solver.incremental import (
    IncrementalSmoother,
    SmootherConfig,
    UpdateReport,
)
from graph_slam_backend.solver.innovation import innovation_distances
from graph_slam_backend.solver.kernel_dispatch import compiled
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.linear_solvers import NotPositiveDefiniteError
from graph_slam_backend.solver.optimizer import gauge_fixed
from graph_slam_backend.solver.tree_marginals import smoother_pair_covariances

__all__ = ["GATE_ROUNDS", "IncrementalJob", "SmootherLink", "incremental_in_use",
           "run_incremental"]

GATE_ROUNDS = 3
"""Most gate rounds (remove the closures that fail, update again) per run."""

CONFIRM_THRESHOLDS = (0.1, 0.01, 0.0)
"""Before a closure is rejected, updates with these fractions of ``relinearize_threshold``
(0: every pose) move the estimate closer to convergence; the closure is rejected only if it
still fails.  A tick's estimate after a long loop is not converged, and judged there, true
closures of city10000 were rejected."""


UNSURE = (0.5, 4.0)
"""An innovation distance between these multiples of ``max_error`` is re-taken nearer the
optimum (:func:`_innovations`)."""


VERIFY_GUARD = 0.05
"""A tree distance within this fraction of a gate bound is re-taken from the reference
(:func:`_verify_distances`)."""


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
    verify: bool = True


class SmootherLink:
    """The smoother of one back-end generation and the prefix of the graph it holds."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.smoother: IncrementalSmoother | None = None
        self.rebuilds = 0
        # after the last job: the graph, its edge rewrites, and the poses, edges and edge
        # rewrites the smoother holds once it has taken that job whole (``_only_appended``)
        self._last_job: tuple[weakref.ref, int, int, int, int] | None = None

    def drop(self) -> None:
        """Forget the smoother (the next job rebuilds it from the graph)."""
        self.smoother = None

    def _only_appended(self, graph: PoseGraph) -> bool:
        """Whether the smoother took the last job whole and ``graph`` only grew since.

        Then the smoother's edges are the graph's first ones (O(1); else
        :meth:`_holds_prefix` compares them): the same graph, no edge rewritten in it
        (:attr:`~PoseGraph.edge_rewrites`) nor in the smoother, which holds just what the
        graph held at the job.
        """
        sm, last = self.smoother, self._last_job
        return (last is not None and sm is not None and last[0]() is graph
                and (graph.edge_rewrites, sm.num_poses, sm.num_edges,
                     sm.graph.edge_rewrites) == last[1:])

    def _holds_prefix(self, graph: PoseGraph, fixed: np.ndarray) -> bool:
        """Whether the smoother holds the graph's first poses and edges (same fixed poses).

        The edges are compared only when :meth:`_only_appended` cannot tell.
        """
        sm = self.smoother
        if (sm is None or sm.failed or sm.num_poses > graph.num_poses
                or sm.num_edges > graph.num_edges):
            return False
        if self._only_appended(graph):
            return bool(np.array_equal(sm.fixed, fixed[: sm.num_poses]))
        return self._same_prefix(graph, fixed)

    def _same_prefix(self, graph: PoseGraph, fixed: np.ndarray) -> bool:
        """Compare every edge the smoother holds with the graph's (the reference check)."""
        sm = self.smoother
        n, m = sm.num_poses, sm.num_edges
        return (np.array_equal(sm.graph.edge_i, graph.edge_i[:m])
                and np.array_equal(sm.graph.edge_j, graph.edge_j[:m])
                and np.array_equal(sm.graph.measurements, graph.measurements[:m])
                and np.array_equal(sm.fixed, fixed[:n]))

    def held_chi2(self, graph: PoseGraph) -> float | None:
        """Return ``chi2(graph)`` from the smoother's kept squared errors, or ``None``.

        Only when the smoother holds exactly the graph (:meth:`_only_appended`, no pose or
        edge more) and the graph's estimate is the smoother's (bit for bit: the result just
        applied): then every edge's value is the one ``chi2`` computes, summed the same
        way, so the total is the same float (O(poses) to check, no edge evaluated).
        """
        sm = self.smoother
        if (sm is None or sm.failed or not self._only_appended(graph)
                or (sm.num_poses, sm.num_edges) != (graph.num_poses, graph.num_edges)):
            return None
        squares = sm.squares_at_estimate()  # re-takes what moved, if anything did
        if not np.array_equal(sm.estimate_view().view(np.int64),
                              np.ascontiguousarray(graph.poses).view(np.int64)):
            return None
        return float(np.sum(squares))

    def job(self, graph: PoseGraph, config: SmootherConfig, refine: bool,
            new_closures: np.ndarray, max_error: float, verify: bool = True
            ) -> IncrementalJob:
        """Copy what the smoother has not seen (call under the back-end's lock)."""
        fixed = gauge_fixed(graph)
        if not self._holds_prefix(graph, fixed):
            self.smoother = IncrementalSmoother(self.dim, config)
            self.rebuilds += 1
        sm = self.smoother
        sm.config = config
        n, m = sm.num_poses, sm.num_edges
        self._last_job = (weakref.ref(graph), graph.edge_rewrites, graph.num_poses,
                          graph.num_edges, sm.graph.edge_rewrites)
        return IncrementalJob(
            smoother=sm, poses=graph.poses[n:].copy(), fixed=fixed[n:].copy(),
            edge_i=graph.edge_i[m:].copy(), edge_j=graph.edge_j[m:].copy(),
            measurements=graph.measurements[m:].copy(),
            information=graph.information[m:].copy(), kind=graph.edge_kind[m:].copy(),
            refine=refine, new_closures=np.asarray(new_closures, np.int64).copy(),
            max_error=float(max_error), verify=bool(verify))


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
    """Return ``sqrt(e^T Omega e)`` of smoother edges ``local`` at the estimate."""
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.sqrt(np.maximum(sm.squared_errors_at_estimate(local), 0.0))
    return np.where(np.isfinite(d), d, np.inf)


@dataclass
class _GateState:
    """One run's gate bookkeeping: the smoother's edges in the graph's numbering, decisions.

    ``graph_edge[k]`` is the graph index of the smoother's edge ``k`` (the identity while
    nothing was removed or re-added); ``rejected`` and ``distances`` are the closures
    removed for good and their test statistics; ``decided`` every closure the gate judged;
    ``verified`` those kept by the innovation test; ``restart`` the cost at the start of
    the last solve after the gate changed the graph (``nan``: it changed nothing).
    """

    graph_edge: np.ndarray
    rejected: list[int]
    distances: list[float]
    decided: set[int]
    verified: list[int]
    restart: float = math.nan

    def local(self, edges: np.ndarray) -> np.ndarray:
        """Smoother indices of graph ``edges`` (all held by the smoother)."""
        order = np.argsort(self.graph_edge, kind="stable")
        return order[np.searchsorted(self.graph_edge, edges, sorter=order)]

    def remove(self, sm: IncrementalSmoother, local: np.ndarray) -> None:
        """Remove smoother edges ``local`` (rejected for good)."""
        if not local.size:
            return
        keep = np.ones(self.graph_edge.size, bool)
        keep[local] = False
        sm.remove_edges(local)
        self.graph_edge = self.graph_edge[keep]



def _seed(sm: IncrementalSmoother, report: UpdateReport) -> None:
    """Follow the closures just re-added at full weight: one update with the kernels off.

    Their kernel weight at the baseline, where they are far off, would be near zero and the
    update would not follow them; the other edges keep the weights of their last
    linearization (frozen), as :func:`~graph_slam_backend.solver.consistency.gated_optimize`
    seeds the batch solve.
    """
    config = sm.config
    sm.config = dataclasses.replace(config, kernels=RobustKernels())
    try:
        seed = sm.update()
    finally:
        sm.config = config
    report.rounds += seed.rounds


def _gate(job: IncrementalJob, state: _GateState, report: UpdateReport, step) -> bool:  # noqa: ANN001
    """Judge the undecided new closures; tell whether the graph changed (another step is due).

    Closures off by more than ``max_error`` are first re-judged after the confirming
    updates of :func:`_confirmed_distances` (each counted in ``report``); those still off
    are disabled in place, the smoother updated without them (the baseline) and, with
    ``verify``, those whose innovation passes there are enabled again and followed
    (:func:`_seed`); the rest are removed (rejected).
    """
    sm = job.smoother
    candidates = np.setdiff1d(job.new_closures, np.fromiter(state.decided, np.int64))
    if not (0.0 < job.max_error < math.inf and candidates.size):
        return False
    d = _confirmed_distances(job, state.local(candidates), report)
    bad = d > job.max_error
    if not bad.any():
        return False
    flagged = candidates[bad]
    score = d[bad]
    if job.verify:
        local = state.local(flagged)
        sm.set_enabled(local, False)
        _add(report, step())
        g = sm.graph
        score = _innovations(job, (g.edge_i[local], g.edge_j[local], g.measurements[local],
                                   g.information[local]), report)
    ok = job.verify & (score <= job.max_error)
    state.decided.update(flagged.tolist())
    state.rejected.extend(flagged[~ok].tolist())
    state.distances.extend(score[~ok].tolist())
    state.remove(sm, state.local(flagged[~ok]))
    if ok.any():
        sm.set_enabled(state.local(flagged[ok]), True)
        state.verified.extend(flagged[ok].tolist())
        _seed(sm, report)
    return True


def _confirmed_distances(job: IncrementalJob, local: np.ndarray,
                         report: UpdateReport) -> np.ndarray:
    """Return the distances of smoother edges ``local``, re-taken after confirming updates.

    A tick's estimate after a long loop is not converged: judged there, true closures of
    city10000 were flagged.  While one of them is off by more than ``max_error``, updates
    with the fractions :data:`CONFIRM_THRESHOLDS` of ``relinearize_threshold`` move the
    estimate closer to convergence (not in a refinement, which is converged); those are
    cheaper there than the innovation test of the closures still off after them.
    """
    sm = job.smoother
    return _while_unsure(job, report, lambda: _distances(sm, local),
                         lambda d: d > job.max_error)


def _innovations(job: IncrementalJob, taken: tuple[np.ndarray, ...],
                 report: UpdateReport) -> np.ndarray:
    """Return the innovation distances of disabled closures at the smoother's baseline.

    ``taken``: their ends, measurements and information; the baseline is the graph without
    them.

    The test means what it says at the optimum without them, and one update from an
    estimate that a wrong closure had pulled is not there yet: while a distance lies
    between the :data:`UNSURE` multiples of ``max_error``, the confirming updates of
    :data:`CONFIRM_THRESHOLDS` move the baseline closer first (true closures in a tick with
    a wrong one to the same keyframe scored 11.4 and 21.5 after one update and passed after
    the confirming ones; clear cases, a true closure's 1-4 or a wrong one's 35-370, need
    none).
    """
    return _while_unsure(
        job, report, lambda: _verify_distances(job.smoother, taken, job.max_error),
        lambda s: (s > job.max_error * UNSURE[0]) & (s < job.max_error * UNSURE[1]))


def _verify_distances(sm: IncrementalSmoother, taken: tuple[np.ndarray, ...],
                      max_error: float) -> np.ndarray:
    """Return the innovation distances of ``taken`` at the smoother's estimate.

    The pair covariances come from the smoother's tree when it factors the graph without
    them (:func:`~graph_slam_backend.solver.tree_marginals.smoother_pair_covariances`: no
    graph copy, no factorization), else from a factorization of that graph.  The tree's
    are taken at ``theta``, the reference's at the estimate; when a distance from the tree
    lies within :data:`VERIFY_GUARD` of a bound the gate decides at (``max_error`` and the
    :data:`UNSURE` band) or is not finite, the reference decides.
    """
    estimate = sm.estimate()
    joint = smoother_pair_covariances(sm, taken[0], taken[1])
    if joint is not None:
        score = innovation_distances(sm.graph, estimate, *taken, joint)
        bounds = max_error * np.array([UNSURE[0], 1.0, UNSURE[1]])
        near = np.abs(score[:, None] / bounds - 1.0) < VERIFY_GUARD
        if np.isfinite(score).all() and not near.any():
            return score
    return innovation_distances(_enabled_graph(sm), estimate, *taken)


def _enabled_graph(sm: IncrementalSmoother) -> PoseGraph:
    """Return a copy of the smoother's graph at its estimate, without its disabled edges."""
    graph = sm.graph.copy()
    graph.set_poses(sm.estimate())
    if not sm.enabled.all():
        graph.remove_edges(np.flatnonzero(~sm.enabled))
    return graph


def _while_unsure(job: IncrementalJob, report: UpdateReport, measure, unsure  # noqa: ANN001
                  ) -> np.ndarray:
    """Return ``measure()``, re-taken after each confirming update while ``unsure`` of it.

    The updates relinearize at the fractions :data:`CONFIRM_THRESHOLDS` of
    ``relinearize_threshold`` (none in a refinement, which is converged); each is counted
    in ``report``.
    """
    sm = job.smoother
    values = measure()
    for fraction in () if job.refine else CONFIRM_THRESHOLDS:
        if not unsure(values).any():
            break
        _add(report, sm.update(fraction * sm.config.relinearize_threshold))
        values = measure()
    return values


def _overruled(job: IncrementalJob, state: _GateState, report: UpdateReport) -> bool:
    """Reject the verified closures the robust objective still leaves off; tell if any."""
    if not state.verified:
        return False
    verified = np.asarray(state.verified, np.int64)
    local = state.local(verified)
    d = _confirmed_distances(job, local, report)
    late = d > job.max_error
    if not late.any():
        return False
    state.remove(job.smoother, local[late])
    state.rejected.extend(verified[late].tolist())
    state.distances.extend(d[late].tolist())
    state.verified = verified[~late].tolist()
    return True


def _add(total: UpdateReport, more: UpdateReport) -> None:
    total.rounds += more.rounds
    total.chi2_history += more.chi2_history


def run_incremental(job: IncrementalJob, screened: np.ndarray | None = None,
                    scores: np.ndarray | None = None) -> GatedOptimizationResult:
    """Add the job's data to its smoother, update or refine, gate (module docstring).

    ``screened`` (graph numbering) and ``scores``: the new closures
    :func:`~graph_slam_backend.solver.consistency.screen_closures` rejected on the graph
    before the run; they never enter the smoother and are reported rejected.
    A smoother whose fronts stop being positive definite is reset from the graph's next
    job (:meth:`SmootherLink.job` sees that it does not hold the prefix), and the run
    reports ``failed`` so that the last good estimate stays.  So does a smoother whose
    edges the gate reordered (a closure taken out and added again goes last).
    """
    sm = job.smoother
    screened = np.zeros(0, np.int64) if screened is None else np.asarray(screened, np.int64)
    scores = np.zeros(screened.size) if scores is None else np.asarray(scores, float)
    held = sm.num_edges
    new = held + np.arange(job.edge_i.size)
    take = ~np.isin(new, screened)
    sm.add_poses(job.poses, job.fixed)
    sm.add_edges(job.edge_i[take], job.edge_j[take], job.measurements[take],
                 job.information[take], job.kind[take])
    old = screened[screened < held]  # already held: a result that was not applied
    sm.remove_edges(old)
    # an update's first chi2 is taken before it changes anything; a refinement's is not
    chi2_initial = sm.cost() if job.refine else math.nan
    step = sm.refine if job.refine else sm.update
    kept = np.ones(held, bool)
    kept[old] = False  # the held edges but ``old``: as setdiff1d, without its sort
    state = _GateState(np.concatenate([np.flatnonzero(kept), new[take]]),
                       screened.tolist(), scores.tolist(), set(screened.tolist()), [])
    start = time.perf_counter()
    try:
        first = step()
        if not job.refine:
            chi2_initial = first.chi2_history[0]
        total = UpdateReport(rounds=first.rounds, chi2_history=list(first.chi2_history))
        for round_ in range(GATE_ROUNDS + 1):
            changed = _gate(job, state, total, step) if round_ < GATE_ROUNDS else False
            changed = changed or _overruled(job, state, total)
            if not changed:
                break
            again = step()
            _add(total, again)
            state.restart = again.chi2_history[0]
    except NotPositiveDefiniteError as exc:
        sm.failed = True  # rebuilt from the graph by the next job
        return GatedOptimizationResult(
            poses=sm.estimate(), status=OptimizationStatus.FAILED,
            message=f"incremental update failed: {exc}", iterations=0,
            chi2_initial=chi2_initial, chi2_final=math.nan)
    if state.verified and not math.isnan(state.restart):
        chi2_initial = state.restart  # the objective changed: judged from the last start
    return _result(job, chi2_initial, total.chi2_history, total.rounds,
                   time.perf_counter() - start, state.rejected, state.distances)
