"""Consistency gate for new loop closures: optimize, check, drop the contradicted ones, redo.

Screen
------
Before the solve, candidates that the estimate they would join clearly refutes (innovation
distance over :data:`SCREEN_FACTOR` times ``max_error``, :func:`screen_closures`) are
rejected: they never pull the solve, and it needs no second one without them.

Rule
----
After an optimization, every *candidate* closure (one added since the previous accepted
optimization) is checked at the optimized poses by its Mahalanobis distance

    d = sqrt(e^T Omega e),   e = t2v(Z_kl^-1 X_k^-1 X_l)

(the raw edge error and information, whatever weight a robust kernel gave it in the solve).
This is the spirit of rtabmap's ``RGBD/OptimizeMaxError``.  A candidate with
``d > max_error`` is *flagged*.  Flagged closures are taken out of the graph and the graph
is optimized again without them **from the pre-run estimate**, so the result is exactly
the optimization of the graph without them; those the second test keeps go back in, the
others are rejected, and the check repeats on the remaining candidates (at most
``max_rounds`` rounds).

Why a Mahalanobis distance and not a chi2 quantile: it is the unit of the Huber / Cauchy
widths of :mod:`graph_slam_backend.solver.kernels`, and one number reads about the same in 2D
(3 degrees of freedom) and 3D (6).  For calibrated covariances ``P(chi2_3 > 25)`` is about
``2e-5`` and ``P(chi2_6 > 25)`` about ``3e-4``, for the innovation before the optimization;
the residual after it is smaller still.  Random wrong closures are typically tens to
thousands of standard deviations off.

With a robust kernel the flag means "the solver did not follow this closure": with DCS
(``phi``) a closure is ignored when accepting it would cost more than about ``3 phi`` in
chi2 *at the estimate the solver starts from*.  Wrong closures land there, and so does a
correct closure with a large innovation: the first closures after a long loop, whose error
in their own covariance is tens of standard deviations when the drift is large.  From the
drifted estimate DCS gives them a weight near zero and the solver stays where it is, however
consistent they are with the map's uncertainty.  The flag is therefore not the verdict.

Second test, the verdict (``verify=True``, the default)
-------------------------------------------------------
The graph without the flagged closures is optimized from the pre-run estimate (the
*baseline*) and each flagged closure's innovation is tested there,
:func:`~graph_slam_backend.solver.innovation.innovation_distances`: its error under its own
covariance *plus* the map's relative covariance of its two keyframes, ``sqrt(D)``, which to
first order is the rise of the least-squares optimum's chi2 it would bring (a true long-loop
closure: 1-4; random wrong closures: 35-370 on the long-loop streams of
``bench/bench_recall.py``).  A closure with ``sqrt(D) <= max_error`` is kept: the kept ones
are first satisfied at full weight (the kernels' weights frozen at the baseline), then the
robust objective is optimized from there, where DCS gives them full weight.  If the kernel
still leaves one off by more than ``max_error`` at that optimum (it contradicts the other
closures), it is rejected after all and the graph without it is optimized from the pre-run
estimate.  With ``verify=False`` every flagged closure is rejected (the kernel's verdict).

Everything here is pure (numpy and the solver): no back-end state.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.innovation import innovation_distances
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.optimizer import OptimizationResult, SolverConfig, optimize
from graph_slam_backend.solver.residuals import (
    edge_errors,
    errors_se2,
    errors_se3,
    weighted_squares,
)
from graph_slam_backend.solver.tree_marginals import screen_pair_covariances

if TYPE_CHECKING:
    from graph_slam_backend.solver.incremental import IncrementalSmoother

__all__ = ["SCREEN_FACTOR", "GatedOptimizationResult", "edge_distances", "gated_optimize",
           "screen_closures"]

SCREEN_FACTOR = 4.0
"""Before the solve, a candidate whose innovation distance at the estimate it would join
exceeds this multiple of ``max_error`` is rejected (:func:`screen_closures`)."""

SCREEN_FROM = 10.0
"""Only candidates off by more than this multiple of ``max_error`` in their own covariance
are screened (the rest meet the gate after the solve, which decides the same)."""


@dataclass
class GatedOptimizationResult(OptimizationResult):
    """An :class:`~graph_slam_backend.solver.optimizer.OptimizationResult` plus what the gate did.

    ``poses``, ``status``, ``message`` and ``chi2_*`` are those of the last solve (on the
    graph without the rejected closures); ``time_s`` and ``iterations`` add up all solves.

    Attributes
    ----------
    checked_edges
        Candidate closure edge indices (in the input graph's numbering).
    rejected_edges
        Those removed, ``(R,)`` int64, input graph numbering, in increasing order.
    rejected_distances
        Their distance in the test that rejected them (``d``, or ``sqrt(D)``).
    verified_edges
        Candidates flagged by the first test but kept after the second.
    gate_solves
        Solves the gate added to the first one (0: every candidate passed at once).
    last_marginal
        The newest pose's marginal covariance when the solver had it at no cost (the
        incremental optimizer's root), else ``None``.
    """

    checked_edges: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rejected_edges: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rejected_distances: np.ndarray = field(default_factory=lambda: np.zeros(0))
    verified_edges: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    gate_solves: int = 0
    last_marginal: np.ndarray | None = None


def edge_distances(graph: PoseGraph, poses: np.ndarray, edges: np.ndarray,
                   measurements: np.ndarray | None = None) -> np.ndarray:
    """Mahalanobis distance ``sqrt(e^T Omega e)`` of some edges at ``poses``.

    Parameters
    ----------
    graph
        The graph holding the edges.
    poses
        ``(N, pose_size)`` estimate (``N = graph.num_poses``).
    edges
        Edge indices, ``(K,)``.
    measurements
        ``(K, pose_size)`` to use instead of the edges' own (a hypothesis about them; the
        information stays the edges').

    Returns
    -------
    numpy.ndarray
        ``(K,)``; ``inf`` where the error is not finite.
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1)
    if not edges.size:
        return np.zeros(0)
    poses = np.asarray(poses, dtype=float)
    xi, xj = poses[graph.edge_i[edges]], poses[graph.edge_j[edges]]
    fn = errors_se2 if graph.dim == 2 else errors_se3
    with np.errstate(invalid="ignore", over="ignore"):
        z = graph.measurements[edges] if measurements is None else measurements
        s = weighted_squares(fn(xi, xj, z), graph.information[edges])
        d = np.sqrt(np.maximum(s, 0.0))
    return np.where(np.isfinite(d), d, np.inf)


def screen_closures(graph: PoseGraph, candidates: np.ndarray, max_error: float,
                    verify: bool = True, smoother: IncrementalSmoother | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Return the candidates clearly refuted by the estimate they would join, and their scores.

    At ``graph``'s estimate (the last optimum, the keyframes since placed by odometry: the
    optimum of the graph without the candidates), a candidate's innovation distance is taken
    against the graph without every candidate; one over :data:`SCREEN_FACTOR` times
    ``max_error`` is rejected before it reaches a solve (random wrong closures score 35-370
    there, true ones 1-4).  Nearer ones are left to the gate after the solve.  The map's
    uncertainty only adds to the closure's own, so the innovation distance is never more
    than the plain one, ``sqrt(e^T Omega e)``; only candidates over :data:`SCREEN_FROM`
    times ``max_error`` in that are tested (one factorization, and none on a tick without
    such a candidate): streamed city10000's true closures are up to 94 standard deviations
    off after 100 keyframes of dead reckoning (``max_error`` 10), random wrong ones 106 and
    more on the helix stream, and testing every true one cost city10000 half its time.
    Nothing is screened without ``verify`` or with the gate off.

    With the incremental ``smoother`` that holds ``graph``'s prefix (the incremental
    optimizer's tick), the covariances come from its Bayes tree, the new keyframes hung
    from it through their odometry (:mod:`~graph_slam_backend.solver.tree_marginals`: two
    walks up the tree per closure, no factorization, no graph copy); when the tree cannot
    give them exactly, and in the batch gate, from a factorization of the graph without
    the candidates (:func:`~graph_slam_backend.solver.marginals.projected_pair_covariances`,
    checked against :func:`~graph_slam_backend.solver.marginals.pair_covariances`).

    Returns
    -------
    tuple of numpy.ndarray
        ``(edges, scores)``, increasing edge order.
    """
    candidates = np.unique(np.asarray(candidates, dtype=np.int64).reshape(-1))
    empty = np.zeros(0, np.int64), np.zeros(0)
    bound = SCREEN_FACTOR * max_error
    if not (verify and 0.0 < max_error < np.inf and candidates.size):
        return empty
    far = candidates[edge_distances(graph, graph.poses, candidates) > SCREEN_FROM * max_error]
    if not far.size:
        return empty
    ends = graph.edge_i[far], graph.edge_j[far]
    joint = None if smoother is None else screen_pair_covariances(smoother, graph,
                                                                   candidates, *ends)
    without = graph if joint is not None else _without(graph, candidates)[0]
    score = innovation_distances(without, graph.poses, *ends, graph.measurements[far],
                                 graph.information[far], joint)
    bad = score > bound
    return far[bad], score[bad]


def _usable(result: OptimizationResult) -> bool:
    return result.status != "failed" and bool(np.isfinite(result.poses).all())


def _without(graph: PoseGraph, edges: np.ndarray) -> tuple[PoseGraph, np.ndarray]:
    """Copy ``graph`` without ``edges``; also return the old-to-new edge index map (-1: gone)."""
    out = graph.copy()
    keep = np.ones(graph.num_edges, dtype=bool)
    keep[edges] = False
    out.remove_edges(edges)
    return out, np.where(keep, np.cumsum(keep) - 1, -1)


def _with_edges(graph: PoseGraph, source: PoseGraph, edges: np.ndarray) -> PoseGraph:
    """Copy ``graph`` with ``source``'s ``edges`` appended (same kinds)."""
    out = graph.copy()
    out.add_edges(source.edge_i[edges], source.edge_j[edges], source.measurements[edges],
                  source.information[edges], source.edge_kind[edges], check_definite=False)
    return out


class _Solver:
    """``optimize`` with the solve count and the time and iterations summed up."""

    def __init__(self, config: SolverConfig) -> None:
        self.config = config
        self.plain = dataclasses.replace(config, kernels=RobustKernels())
        self.solves = 0
        self.time_s = 0.0
        self.iterations = 0

    def __call__(
        self,
        graph: PoseGraph,
        poses: np.ndarray | None = None,
        frozen_weights: np.ndarray | None = None,
    ) -> OptimizationResult:
        """Optimize ``graph`` from ``poses`` (default: its own).

        With ``frozen_weights`` the kernels are off and every edge's squared error is
        multiplied by its fixed weight (a quadratic objective).
        """
        if poses is not None:
            graph.set_poses(poses)
        if frozen_weights is None:
            result = optimize(graph, self.config)
        else:
            result = optimize(graph, self.plain, edge_weights=frozen_weights)
        self.solves += 1
        self.time_s += result.time_s
        self.iterations += result.iterations
        return result

    def irls_weights(self, graph: PoseGraph, poses: np.ndarray) -> tuple[np.ndarray, float]:
        """Compute the kernels' weights ``rho'(s)`` at ``poses`` and the frozen objective there."""
        s = weighted_squares(edge_errors(graph, poses), graph.information)
        if self.config.kernels.active:
            _, w = self.config.kernels.cost_and_weight(s, graph.edge_kind)
        else:
            w = np.ones_like(s)
        return w, float(np.sum(w * s))


def gated_optimize(
    graph: PoseGraph,
    config: SolverConfig,
    candidates: np.ndarray,
    max_error: float,
    verify: bool = True,
    max_rounds: int = 3,
) -> GatedOptimizationResult:
    """Optimize ``graph`` and gate the candidate closures (see the module docstring).

    Parameters
    ----------
    graph
        The graph; not modified (copies are made when closures are removed or tested).
    config
        Solver settings.
    candidates
        Edge indices of the closures to check.
    max_error
        Threshold of both tests (a Mahalanobis distance); ``<= 0`` or ``inf`` disables
        the gate (a plain optimization).
    verify
        Run the second test (the innovation test); without it every flagged closure is
        rejected.
    max_rounds
        Rounds of flag-and-verify.

    Returns
    -------
    GatedOptimizationResult
        If a solve fails, the failed result is returned at once (the caller keeps its last
        good estimate), with the closures rejected so far.
    """
    candidates = np.unique(np.asarray(candidates, dtype=np.int64).reshape(-1))
    solve = _Solver(config)
    start = graph.poses.copy()
    gate = 0.0 < max_error < np.inf and candidates.size > 0
    work = _WorkingGraph(graph, np.arange(graph.num_edges), candidates, np.zeros(0, np.int64))
    screened, scores = screen_closures(graph, candidates, max_error, verify)
    if screened.size:
        work.reject(screened, scores)
        work.drop(screened)
    result = solve(work.graph)
    for _ in range(max_rounds if gate else 0):
        if not (work.remaining.size and _usable(result)):
            break
        result, done = _gate_round(solve, work, result, start, max_error, verify)
        if done:
            break
    if gate and _usable(result) and work.verified.size:
        # The robust kernel may still overrule a verified closure: then it goes too.
        d = edge_distances(work.graph, result.poses, work.verified)
        if (d > max_error).any():
            late = work.verified[d > max_error]
            work.reject(late, d[d > max_error])
            work.drop(late)
            result = solve(work.graph, start)
    out_rejected = np.concatenate(work.rejected) if work.rejected else np.zeros(0, np.int64)
    out_distances = np.concatenate(work.distances) if work.distances else np.zeros(0)
    order = np.argsort(out_rejected)
    return GatedOptimizationResult(
        poses=result.poses, status=result.status, message=result.message,
        iterations=solve.iterations, chi2_initial=result.chi2_initial,
        chi2_final=result.chi2_final, chi2_history=list(result.chi2_history),
        time_s=solve.time_s, initialization=result.initialization, algorithm=result.algorithm,
        linear_solver=result.linear_solver, checked_edges=candidates,
        rejected_edges=out_rejected[order].astype(np.int64),
        rejected_distances=out_distances[order],
        verified_edges=np.sort(work.original[work.verified]).astype(np.int64),
        gate_solves=solve.solves - 1,
    )


@dataclass
class _WorkingGraph:
    """The graph without the closures rejected so far, and its edge bookkeeping.

    ``original`` maps the working graph's edges to the input numbering; ``remaining`` (not
    yet flagged candidates) and ``verified`` are in the working numbering; ``rejected`` and
    ``distances`` collect what was rejected, in the input numbering.
    """

    graph: PoseGraph
    original: np.ndarray
    remaining: np.ndarray
    verified: np.ndarray
    rejected: list[np.ndarray] = field(default_factory=list)
    distances: list[np.ndarray] = field(default_factory=list)

    def reject(self, edges: np.ndarray, distances: np.ndarray) -> None:
        """Record working-numbered ``edges`` as rejected with their test statistics."""
        self.rejected.append(self.original[edges])
        self.distances.append(distances)

    def drop(self, edges: np.ndarray) -> None:
        """Remove working-numbered ``edges`` from the graph and renumber the bookkeeping."""
        self.graph, index_map = _without(self.graph, edges)
        self.original = self.original[index_map >= 0]
        self.remaining = index_map[np.setdiff1d(self.remaining, edges)]
        self.verified = index_map[np.setdiff1d(self.verified, edges)]


def _gate_round(
    solve: _Solver,
    work: _WorkingGraph,
    result: OptimizationResult,
    start: np.ndarray,
    max_error: float,
    verify: bool,
) -> tuple[OptimizationResult, bool]:
    """One round of flag-and-verify; returns the new result and whether the gate is done.

    Flags the remaining candidates over ``max_error`` at ``result``, solves the graph
    without all of them from ``start`` (the baseline), keeps those whose innovation there
    passes (``verify``, :func:`~graph_slam_backend.solver.innovation.innovation_distances`)
    and rejects the rest.  The kept ones are first satisfied at full weight (the kernels'
    weights frozen at the baseline), then the robust objective is optimized from there.
    """
    d = edge_distances(work.graph, result.poses, work.remaining)
    over = d > max_error
    if not over.any():
        return result, True
    flagged, score = work.remaining[over], d[over]
    without, _ = _without(work.graph, flagged)
    base = solve(without, start)
    if not _usable(base):
        return base, True
    if verify:
        g = work.graph
        score = innovation_distances(without, base.poses, g.edge_i[flagged], g.edge_j[flagged],
                                     g.measurements[flagged], g.information[flagged])
    ok = verify & (score <= max_error)
    good = flagged[ok]
    work.reject(flagged[~ok], score[~ok])
    work.remaining = np.setdiff1d(work.remaining, flagged)
    work.verified = np.union1d(work.verified, good)
    if not good.size:  # every flagged closure goes: the result is the baseline
        work.drop(flagged)
        return base, False
    weights, _ = solve.irls_weights(without, base.poses)
    seed = solve(_with_edges(without, work.graph, good), base.poses,
                 np.append(weights, np.ones(good.size))).poses
    work.drop(flagged[~ok])
    return solve(work.graph, seed), False
