"""Batch optimization of a graph with wrong loop closures: DCS stages, then a clean refit.

Measured on m3500 and city10000 with 10 % and 25 % random wrong closures and on simulated 2D and
3D graphs (``bench/bench_outliers.py``, ``test/test_robust.py``): DCS with ``phi = 1`` from the
odometry (or chordal) estimate finds the right basin on the public datasets but not on graphs
with tight information, where ``phi = 10`` does and ``phi = 1`` alone does not; ``phi = 1`` then
``phi = 10`` warm-started works on all of them. DCS also down-weights good closures a little,
which costs accuracy, so the last step drops the loop closures that are inconsistent at the
robust estimate (chi2 above a high quantile) and solves plain least squares over the rest.

That test alone drops correct closures: at the DCS estimate a closure that DCS down-weighted
has a large residual even when the plain optimum satisfies it (the clean intel.g2o lost 134
of its 256 closures, all of which are below the threshold at the plain optimum).  So the
refit is repeated: every closure consistent (same threshold) at the last refit's estimate
is re-admitted and least squares is solved again from there, until no closure is added (at
most ``_MAX_READMISSION_ROUNDS`` refits).  The inlier set only grows; a wrong closure stays
out, since it is off at every estimate that follows the others.  Last, if closures are still
out, least squares over *all* edges is solved from that estimate: if every closure passes the
test at its optimum, there is no outlier and that optimum is the result (on clean graphs the
refit over a subset can sit in another basin than the whole graph's).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels, RobustPipelineConfig
from graph_slam_backend.solver.optimizer import OptimizationResult, Optimizer, SolverConfig
from graph_slam_backend.solver.residuals import edge_errors, weighted_squares

# Refits over the inliers, each re-admitting the closures consistent at the previous refit.
_MAX_READMISSION_ROUNDS = 6


@dataclass
class RobustResult:
    """Outcome of :func:`optimize_robust`.

    Attributes
    ----------
    poses : np.ndarray
        The estimate: least squares over the inlier edges.
    inliers : np.ndarray
        Per edge, whether it was kept (odometry edges always are).
    final : OptimizationResult
        The last solve (its chi2 is over the inliers).
    time_s : float
        Wall time of all stages.

    """

    poses: np.ndarray
    inliers: np.ndarray
    final: OptimizationResult
    time_s: float

    @property
    def rejected(self) -> np.ndarray:
        """Indices of the loop closures that were dropped."""
        return np.flatnonzero(~self.inliers)


def optimize_robust(graph: PoseGraph, config: SolverConfig | None = None,
                    pipeline: RobustPipelineConfig | None = None) -> RobustResult:
    """Optimize a graph whose loop closures may be wrong (see the module docstring).

    Parameters
    ----------
    graph : PoseGraph
        The graph; its poses are the initial estimate. It is not modified.
    config : SolverConfig, optional
        Solver settings of every stage (its kernels are replaced by the stages' own).
    pipeline : RobustPipelineConfig, optional
        The DCS schedule and the inlier test.

    Returns
    -------
    RobustResult
        The estimate, the inlier mask and the last solve.

    """
    start = time.perf_counter()
    config = config or SolverConfig()
    pipeline = pipeline or RobustPipelineConfig()
    optimizer = Optimizer(config)
    work = graph.copy()
    for stage, phi in enumerate(pipeline.dcs_schedule):
        kernels = RobustKernels(loop_closure=RobustKernel("dcs", phi))
        stage_config = replace(config, kernels=kernels,
                               initialization=config.initialization if stage == 0 else "none")
        work.set_poses(optimizer.optimize(work, config=stage_config).poses)
    from scipy.stats import chi2 as chi2_distribution  # here: scipy.stats takes ~1 s to import

    threshold = chi2_distribution.ppf(pipeline.inlier_probability, graph.tangent_size)
    plain = replace(config, kernels=RobustKernels(), initialization="none")
    inliers = np.zeros(graph.num_edges, dtype=bool)
    for _ in range(_MAX_READMISSION_ROUNDS):
        grown = inliers | _inliers_at(work, threshold)
        if inliers.any() and not (grown & ~inliers).any():
            break
        inliers = grown
        final = optimizer.optimize(work, inliers.astype(float), plain)
        work.set_poses(final.poses)
    if not inliers.all():
        final, inliers = _all_in_check(optimizer, work, plain, threshold, final, inliers)
    return RobustResult(final.poses, inliers, final, time.perf_counter() - start)


def _all_in_check(optimizer: Optimizer, work: PoseGraph, plain: SolverConfig, threshold: float,
                  final: OptimizationResult, inliers: np.ndarray
                  ) -> tuple[OptimizationResult, np.ndarray]:
    """Solve least squares over every edge from the estimate; keep it if no closure is off.

    When all loop closures pass the inlier test at that optimum, none is an outlier and the
    graph is solved as a whole (a clean graph reaches the plain optimum).
    """
    candidate = optimizer.optimize(work, None, plain)
    if candidate.status != "failed" and np.isfinite(candidate.poses).all() \
            and _inliers_at(work, threshold, candidate.poses).all():
        return candidate, np.ones_like(inliers)
    return final, inliers


def _inliers_at(graph: PoseGraph, threshold: float, poses: np.ndarray | None = None
                ) -> np.ndarray:
    """Mark odometry edges and closures with chi2 at ``poses`` (the graph's) ``<= threshold``."""
    squares = weighted_squares(edge_errors(graph, poses), graph.information)
    return (graph.edge_kind != EdgeKind.LOOP_CLOSURE) | (squares <= threshold)
