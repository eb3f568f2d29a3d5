"""Factor graphs (poses, points, priors) in the one optimizer: system, optimum, gauge.

The normal equations are checked against a dense assembly of the same analytic Jacobians,
the optimum against scipy's ``least_squares`` on the stacked whitened residuals (an
independent solver, numerical Jacobians), and pose-only factor graphs against the pose-graph
path bit for bit.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from factor_graphs import group_of, make_graph
from scipy.optimize import least_squares

from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.solver.factor_linearization import FactorProblem, factor_gauge
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.linearization import Objective
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.point_factors import observation_terms
from graph_slam_backend.solver.prior_factors import pose_prior_terms, position_prior_terms
from graph_slam_backend.solver.residuals import edge_errors, linearize


def _whitened(graph: FactorGraph, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Every factor's error times the Cholesky factor of its information, stacked."""
    dim = graph.dim
    obs, pp, xp = graph.observations, graph.pose_priors, graph.position_priors
    parts = [(edge_errors(graph.poses, poses), graph.poses.information),
             (observation_terms(dim, poses, points, obs.pose, obs.point, obs.measurement,
                                obs.offset, False)[0], obs.information),
             (pose_prior_terms(dim, poses, pp.pose, pp.measurement, pp.offset, False)[0],
              pp.information),
             (position_prior_terms(dim, poses, xp.pose, xp.measurement, False)[0],
              xp.information)]
    out = [np.einsum("kji,kj->ki", np.linalg.cholesky(w), e).reshape(-1)
           for e, w in parts if e.shape[0]]
    return np.concatenate(out)


def _reference_optimum(graph: FactorGraph, fixed: np.ndarray) -> float:
    """chi2 at scipy's least-squares optimum over the same increments (numerical Jacobian)."""
    dim, group = graph.dim, group_of(graph.dim)
    d = 3 if dim == 2 else 6
    x0, p0 = graph.poses.poses, graph.points
    free = ~fixed

    def residual(v: np.ndarray) -> np.ndarray:
        inc = np.zeros((x0.shape[0], d))
        inc[free] = v[: free.sum() * d].reshape(-1, d)
        return _whitened(graph, group.retract(x0, inc),
                         p0 + v[free.sum() * d:].reshape(-1, dim))

    sol = least_squares(residual, np.zeros(free.sum() * d + p0.size), xtol=1e-15,
                        ftol=1e-15, gtol=1e-15)
    return float(sol.fun @ sol.fun)


@pytest.mark.parametrize("dim", [2, 3])
def test_normal_equations_match_a_dense_assembly(dim: int) -> None:
    graph = make_graph(dim, seed=1)
    problem = FactorProblem.build(graph, Objective(graph.poses, RobustKernels(), None))
    lin = problem.start()
    h_data, b = lin.system()
    h = problem.pattern.to_csc(h_data).toarray()
    # dense J over the free variables, from the same factor Jacobians, one factor at a time
    lay = problem.layout
    rows = []
    d = graph.poses.tangent_size
    _, a_e, b_e = linearize(graph.poses, graph.poses.poses)
    blocks = [([(i, a_e[k]), (j, b_e[k])], graph.poses.information[k])
              for k, (i, j) in enumerate(zip(graph.poses.edge_i, graph.poses.edge_j,
                                             strict=True))]
    obs = graph.observations
    _, jx, jl = observation_terms(dim, graph.poses.poses, graph.points, obs.pose, obs.point,
                                  obs.measurement, obs.offset)
    blocks += [([(obs.pose[k], jx[k]), (lay.num_poses + obs.point[k], jl[k])],
                obs.information[k]) for k in range(obs.count)]
    pp = graph.pose_priors
    _, jp = pose_prior_terms(dim, graph.poses.poses, pp.pose, pp.measurement, pp.offset)
    blocks += [([(pp.pose[k], jp[k])], pp.information[k]) for k in range(pp.count)]
    xp = graph.position_priors
    _, jq = position_prior_terms(dim, graph.poses.poses, xp.pose, xp.measurement)
    blocks += [([(xp.pose[k], jq[k])], xp.information[k]) for k in range(xp.count)]
    dense = np.zeros((lay.num_vars, lay.num_vars))
    for parts, w in blocks:
        j = np.zeros((parts[0][1].shape[0], lay.num_vars))
        for node, jac in parts:
            if lay.start[node] >= 0:
                j[:, lay.start[node]:lay.start[node] + jac.shape[1]] = jac
        rows.append(j)
        dense += j.T @ w @ j
    np.testing.assert_allclose(h, dense, rtol=1e-12, atol=1e-9)
    assert d in (3, 6)
    assert np.all(np.isfinite(b))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("priors", [True, False])
def test_optimum_matches_least_squares(dim: int, priors: bool) -> None:
    graph = make_graph(dim, seed=2, priors=priors, poses=25 if dim == 2 else 12,
                       points=8 if dim == 2 else 5)
    result = optimize(graph, SolverConfig(relative_tolerance=1e-14))
    assert result.status == "converged", result.message
    reference = _reference_optimum(graph, factor_gauge(graph))
    assert result.chi2_final <= reference * (1 + 1e-9) + 1e-12
    assert result.chi2_final >= reference * (1 - 1e-6)
    assert result.points.shape == graph.points.shape


def test_gauge_follows_the_absolute_factors() -> None:
    with_priors = make_graph(2, priors=True)
    assert not factor_gauge(with_priors).any()
    result = optimize(with_priors)
    assert not np.allclose(result.poses[0], with_priors.poses.poses[0])
    without = make_graph(2, priors=False)
    assert factor_gauge(without).tolist() == [True] + [False] * (without.poses.num_poses - 1)
    result = optimize(without)
    np.testing.assert_array_equal(result.poses[0], without.poses.poses[0])


def test_undetermined_point_is_reported_not_nan(caplog: pytest.LogCaptureFixture) -> None:
    graph = make_graph(2, priors=False)
    graph.add_points(np.array([[100.0, -3.0], [np.nan, np.nan]])[:1])  # never observed
    with caplog.at_level(logging.WARNING):
        result = optimize(graph)
    assert result.status == "converged"
    assert result.undetermined_points == 1
    assert "1 of 9 points cannot be determined" in caplog.text
    np.testing.assert_array_equal(result.points[-1], [100.0, -3.0])
    assert np.all(np.isfinite(result.points)) and np.all(np.isfinite(result.poses))


@pytest.mark.parametrize("dim", [2, 3])
def test_pose_only_factor_graph_is_the_pose_graph_path(dim: int) -> None:
    graph = make_graph(dim, priors=False, points=0)
    graph = FactorGraph(graph.poses)
    a = optimize(graph)
    b = optimize(graph.poses)
    np.testing.assert_array_equal(a.poses, b.poses)
    assert a.chi2_final == b.chi2_final and a.iterations == b.iterations


@pytest.mark.parametrize("algorithm", ["gn", "lm", "auto"])
def test_every_algorithm_reaches_the_same_optimum(algorithm: str) -> None:
    graph = make_graph(3, seed=4)
    result = optimize(graph, SolverConfig(algorithm=algorithm, relative_tolerance=1e-12))
    reference = optimize(graph, SolverConfig(algorithm="gn", relative_tolerance=1e-14))
    assert result.chi2_final == pytest.approx(reference.chi2_final, rel=1e-9)
