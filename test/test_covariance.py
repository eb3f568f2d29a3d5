"""Marginal and relative covariances against a dense inverse of H on small graphs."""

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.graph.pose_graph import GraphError
from graph_slam_backend.solver.linear_system import build_pattern, edge_blocks, fill
from graph_slam_backend.solver.marginals import marginal_covariances, relative_covariance
from graph_slam_backend.solver.optimizer import optimize
from graph_slam_backend.solver.residuals import linearize


def dense_h(graph, fixed):
    pattern = build_pattern(graph.edge_i, graph.edge_j, fixed, graph.tangent_size)
    e, a, b = linearize(graph)
    h_data, _ = fill(pattern, *edge_blocks(a, b, graph.information, e))
    return pattern.to_csc(h_data).toarray()


def solved(scenario, n=40):
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=n, seed=1)).graph
    graph.set_poses(optimize(graph).poses)
    return graph


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
@pytest.mark.parametrize("linear_solver", ["scipy", "auto"])
def test_marginals_equal_blocks_of_dense_inverse(scenario, linear_solver):
    graph = solved(scenario)
    d = graph.tangent_size
    fixed = np.zeros(graph.num_poses, bool)
    fixed[0] = True
    inverse = np.linalg.inv(dense_h(graph, fixed))
    picks = np.array([1, 5, 17, graph.num_poses - 1])
    cov = marginal_covariances(graph, picks, linear_solver)
    for k, p in enumerate(picks):
        s = (p - 1) * d  # pose 0 is suppressed
        assert np.allclose(cov[k], inverse[s:s + d, s:s + d], rtol=1e-8, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.allclose(marginal_covariances(graph, [0]), 0.0)  # the gauge pose


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_relative_covariance_suppresses_pose_i(scenario):
    graph = solved(scenario, 30)
    d = graph.tangent_size
    i, j = 12, 20
    fixed = np.zeros(graph.num_poses, bool)
    fixed[i] = True
    inverse = np.linalg.inv(dense_h(graph, fixed))
    s = (j - 1) * d  # one pose (i < j) removed before j
    assert np.allclose(relative_covariance(graph, i, j), inverse[s:s + d, s:s + d], rtol=1e-8)
    # It does not depend on which pose holds the gauge elsewhere: pose 0 is not involved.
    assert not np.allclose(relative_covariance(graph, i, j), marginal_covariances(graph, [j])[0])


def test_many_poses_in_batches_and_bad_indices():
    graph = solved("manhattan", 300)
    cov = marginal_covariances(graph, np.arange(1, 300))
    assert cov.shape == (299, 3, 3)
    assert np.all(np.diagonal(cov, axis1=1, axis2=2) > 0)
    with pytest.raises(GraphError):
        marginal_covariances(graph, [300])
    with pytest.raises(GraphError):
        relative_covariance(graph, 3, 3)
