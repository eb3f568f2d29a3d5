"""Batch optimization of a factor graph whose priors (position fixes) and closures may be wrong.

The pipeline of :mod:`graph_slam_backend.solver.robust_pipeline` applied to a
:class:`~graph_slam_backend.graph.factor_graph.FactorGraph`: warm-started DCS stages (the
same ``phi`` schedule) with the kernel on the loop closures *and* on the pose and position
priors, then plain least squares over the factors consistent at that estimate (chi2 below
the ``inlier_probability`` quantile of the chi-square distribution with the factor's
degrees of freedom), re-admitting those consistent at each refit until none is added.
Odometry edges and point observations are trusted. A GPS fix 20-50 m off among fixes of
1-3 m is far outside the quantile at the robust estimate, and is dropped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.solver.factor_linearization import FactorProblem
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels, RobustPipelineConfig
from graph_slam_backend.solver.linearization import Objective
from graph_slam_backend.solver.optimizer import OptimizationResult, Optimizer, SolverConfig
from graph_slam_backend.solver.residuals import weighted_squares

_MAX_READMISSION_ROUNDS = 6


@dataclass
class FactorRobustResult:
    """Outcome of :func:`optimize_robust_factors`: the last solve and what was kept."""

    final: OptimizationResult
    edge_inliers: np.ndarray
    pose_prior_inliers: np.ndarray
    position_prior_inliers: np.ndarray
    time_s: float

    @property
    def rejected(self) -> dict[str, np.ndarray]:
        """Indices of the dropped loop closures, pose priors and position priors."""
        return {"loop_closures": np.flatnonzero(~self.edge_inliers),
                "pose_priors": np.flatnonzero(~self.pose_prior_inliers),
                "position_priors": np.flatnonzero(~self.position_prior_inliers)}


def _consistent(graph: FactorGraph, result: OptimizationResult, thresholds: tuple
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return which closures (odometry: always), pose priors and position priors pass."""
    problem = FactorProblem.build(graph, Objective(graph.poses, RobustKernels(), None))
    lin = problem.start(result.poses, result.points)
    pg = graph.poses
    edges = ((pg.edge_kind != EdgeKind.LOOP_CLOSURE)
             | (weighted_squares(lin.edge_errors, pg.information) <= thresholds[0]))
    terms = problem.kind_terms(result.poses, result.points, jacobians=False)
    out = [edges]
    for index, count, limit in ((2, graph.pose_priors.count, thresholds[1]),
                                (3, graph.position_priors.count, thresholds[2])):
        if not count:
            out.append(np.ones(0, bool))
            continue
        errors, _, info = terms[index]
        out.append(weighted_squares(errors, info) <= limit)
    return out[0], out[1], out[2]


def optimize_robust_factors(graph: FactorGraph, config: SolverConfig | None = None,
                            pipeline: RobustPipelineConfig | None = None) -> FactorRobustResult:
    """Optimize a factor graph whose closures and priors may be wrong (module docstring)."""
    from scipy.stats import chi2 as chi2_distribution  # here: scipy.stats is slow to import

    start = time.perf_counter()
    config = config or SolverConfig()
    pipeline = pipeline or RobustPipelineConfig()
    optimizer = Optimizer(config)
    work = graph
    result = None
    for phi in pipeline.dcs_schedule:
        dcs = RobustKernel("dcs", phi)
        stage = replace(config, kernels=RobustKernels(loop_closure=dcs, priors=dcs))
        result = optimizer.optimize(work, config=stage)
        work = work.with_estimate(result.poses, result.points)
    p = pipeline.inlier_probability
    thresholds = (chi2_distribution.ppf(p, graph.poses.tangent_size),
                  chi2_distribution.ppf(p, graph.poses.tangent_size),
                  chi2_distribution.ppf(p, graph.dim))
    plain = replace(config, kernels=RobustKernels())
    kept = [np.zeros(graph.poses.num_edges, bool), np.zeros(graph.pose_priors.count, bool),
            np.zeros(graph.position_priors.count, bool)]
    for _ in range(_MAX_READMISSION_ROUNDS):
        passing = _consistent(work, result, thresholds)
        grown = [k | c for k, c in zip(kept, passing, strict=True)]
        if any(k.any() for k in kept) and not any((g & ~k).any() for g, k in
                                                  zip(grown, kept, strict=True)):
            break
        kept = grown
        result = optimizer.optimize(work, kept[0].astype(float), plain,
                                    (kept[1].astype(float), kept[2].astype(float)))
        work = work.with_estimate(result.poses, result.points)
    return FactorRobustResult(result, kept[0], kept[1], kept[2], time.perf_counter() - start)
