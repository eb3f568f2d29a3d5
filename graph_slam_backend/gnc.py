"""Graduated non-convexity (GNC) with the Geman-McClure cost, for batch outlier rejection.

Robust kernels alone do not survive a cold start with many wrong loop closures: from an
odometry initial guess the wrong closures pull the estimate into a wrong basin before the
kernel can down-weight them. GNC (Yang, Antonante, Tzoumas, Carlone, 2020) starts from a
convex surrogate of the Geman-McClure cost ``rho_mu(s) = mu c^2 s / (mu c^2 + s)`` (``s`` the
squared Mahalanobis error, ``c^2`` the inlier threshold) with a large ``mu`` and lowers ``mu``
step by step to 1; at every step the weights ``w = (mu c^2 / (s + mu c^2))^2`` are fixed and a
weighted least-squares problem is solved. GNC needs each weighted problem solved to its global
optimum, which a local Gauss-Newton from a contaminated estimate does not give. So GNC runs on
the two convex stages of the chordal initialization (:mod:`graph_slam_backend.initialization`):
first on the relaxed rotations, then on the translations given the inlier rotations; each
stage is a linear least-squares problem solved exactly. Loop closures kept by both stages are
the inliers; Gauss-Newton then solves the full problem over them from the chordal estimate.
Odometry edges are trusted (weight 1) unless ``robustify_odometry`` is set.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2 as chi2_distribution

from graph_slam_backend.graph import EdgeKind, PoseGraph
from graph_slam_backend.initialization import (
    LinearProblem,
    LinearStage,
    poses_from,
    project_rotations,
    rotation_problem,
    rotations_from,
    translation_problem,
)
from graph_slam_backend.linear_solvers import make_linear_solver
from graph_slam_backend.residuals import edge_errors, weighted_squares
from graph_slam_backend.solver import OptimizationResult, Optimizer, SolverConfig, gauge_fixed


@dataclass
class GncConfig:
    """Settings of :func:`optimize_gnc`.

    Attributes
    ----------
    inlier_probability : float
        The inlier threshold ``c^2`` is the chi-square quantile of this probability with as
        many degrees of freedom as a pose has.
    mu_factor : float
        ``mu`` is divided by this at every stage.
    max_stages : int
        Upper bound on the number of stages.
    robustify_odometry : bool
        Also weight odometry edges (default: they are trusted).
    readmission_rounds : int
        Rounds of re-testing every closure against the full problem's solution.
    readmission_probability : float
        A closure is (re)admitted when its chi2 at that solution is below the quantile of this
        probability. It is looser than ``inlier_probability`` because an edge left out of a
        solution fits it worse than one in it (its prediction error adds to its own noise).

    """

    inlier_probability: float = 0.99
    mu_factor: float = 1.4
    max_stages: int = 100
    robustify_odometry: bool = False
    readmission_rounds: int = 3
    readmission_probability: float = 0.999999


@dataclass
class GncResult:
    """Outcome of :func:`optimize_gnc`."""

    poses: np.ndarray
    weights: np.ndarray
    inliers: np.ndarray
    stages: int
    final: OptimizationResult
    time_s: float

    @property
    def outliers(self) -> np.ndarray:
        """Indices of the edges declared outliers."""
        return np.flatnonzero(~self.inliers)


def _project_relaxed(graph: PoseGraph, solutions: list[np.ndarray]) -> list[np.ndarray]:
    """Project relaxed rotation solutions onto rotations, in the relaxed layout.

    The relaxation lets inconsistent rotations shrink towards zero, which makes every residual
    look small; residuals are therefore measured on the projected rotations.
    """
    if graph.dim == 2:
        (u,) = solutions
        norms = np.linalg.norm(u, axis=1, keepdims=True)
        return [u / np.where(norms > 0.0, norms, 1.0)]
    rotations = project_rotations(np.stack(solutions, 1))
    return [rotations[:, k, :] for k in range(3)]


def _graduate(stage: LinearStage, problem: LinearProblem, factor: float, robust: np.ndarray,
              c2: float, gnc: GncConfig, project: bool) -> tuple[list[np.ndarray], np.ndarray,
                                                                 int]:
    """Run GNC-GM on one linear problem; return the solutions, weights and stage count."""
    graph = stage.graph
    weights = np.ones(graph.num_edges)

    def residuals(solutions: list[np.ndarray]) -> np.ndarray:
        if project:
            solutions = _project_relaxed(graph, solutions)
        return problem.residuals(solutions, graph.edge_i, graph.edge_j) * factor

    solutions = stage.solve(problem, weights)
    s = residuals(solutions)
    mu = max(2.0 * float(s[robust].max(initial=0.0)) / c2, 1.0)
    stages = 0
    while robust.any() and stages < gnc.max_stages:
        weights[robust] = (mu * c2 / (s[robust] + mu * c2)) ** 2
        solutions = stage.solve(problem, weights)
        s = residuals(solutions)
        stages += 1
        if mu <= 1.0:
            break
        mu = max(mu / gnc.mu_factor, 1.0)
    weights[robust] = (c2 / (s[robust] + c2)) ** 2
    return solutions, weights, stages


def optimize_gnc(graph: PoseGraph, config: SolverConfig | None = None,
                 gnc: GncConfig | None = None) -> GncResult:
    """Optimize a graph with some wrong loop closures by graduated non-convexity.

    Parameters
    ----------
    graph : PoseGraph
        The graph. Its estimate is not needed (the stages are convex); not modified.
    config : SolverConfig, optional
        Settings of the final Gauss-Newton solve over the inliers (kernels are ignored).
    gnc : GncConfig, optional
        GNC settings.

    Returns
    -------
    GncResult
        The final estimate (least squares over the inliers), weights and inlier mask.

    """
    start = time.perf_counter()
    config = replace(config or SolverConfig(), kernels=SolverConfig().kernels,
                     initialization="none")
    gnc = gnc or GncConfig()
    robust = np.ones(graph.num_edges, bool) if gnc.robustify_odometry else (
        graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    fixed = gauge_fixed(graph)
    stage = LinearStage(graph, fixed, 2 if graph.dim == 2 else 3,
                        make_linear_solver(config.linear_solver))
    rotation_dof = 1 if graph.dim == 2 else 3
    rot_problem, factor = rotation_problem(graph)
    rot_solutions, rot_weights, rot_stages = _graduate(
        stage, rot_problem, factor, robust, _threshold(gnc, rotation_dof), gnc, project=True)
    rotations = rotations_from(graph, fixed, rot_solutions)
    rot_inlier = rot_weights >= 0.5
    trans_problem = translation_problem(graph, rotations)
    (translations,), trans_weights, trans_stages = _graduate(
        stage, _masked(trans_problem, rot_inlier), 1.0, robust & rot_inlier,
        _threshold(gnc, graph.dim), gnc, project=False)
    inliers = ~robust | (rot_inlier & (trans_weights >= 0.5))
    work = graph.copy()
    work.set_poses(poses_from(graph, fixed, rotations, translations))
    optimizer = Optimizer(config)
    final = optimizer.optimize(work, inliers.astype(float))
    # The convex stages see approximate errors: re-admit closures that the full problem, at
    # its solution over the inliers, finds consistent (and drop any it does not).
    c2_full = float(chi2_distribution.ppf(gnc.readmission_probability, graph.tangent_size))
    for _ in range(gnc.readmission_rounds):
        s = weighted_squares(edge_errors(graph, final.poses), graph.information)
        updated = ~robust | (s <= c2_full)
        if np.array_equal(updated, inliers):
            break
        inliers = updated
        work.set_poses(final.poses)
        final = optimizer.optimize(work, inliers.astype(float))
    weights = np.minimum(rot_weights, trans_weights)
    return GncResult(final.poses, weights, inliers, rot_stages + trans_stages, final,
                     time.perf_counter() - start)


def _threshold(gnc: GncConfig, dof: int) -> float:
    return float(chi2_distribution.ppf(gnc.inlier_probability, dof))


def _masked(problem: LinearProblem, keep: np.ndarray) -> LinearProblem:
    """Return the problem with the information of dropped edges set to zero."""
    return replace(problem, information=problem.information * keep[:, None, None])
