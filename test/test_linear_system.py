"""Assembly of H and b: the two-node example, agreement with dense J^T Omega J, fixed poses."""

import numpy as np

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.linear_solvers import (
    ScipyCholesky,
    cholmod_available,
    make_linear_solver,
)
from graph_slam_backend.solver.linear_system import build_pattern, edge_blocks, expand_step, fill
from graph_slam_backend.solver.residuals import linearize


def assemble(graph, fixed):
    pattern = build_pattern(graph.edge_i, graph.edge_j, fixed, graph.tangent_size)
    e, a, b = linearize(graph)
    h_data, grad = fill(pattern, *edge_blocks(a, b, graph.information, e))
    return pattern, pattern.to_csc(h_data).toarray(), grad


def two_node_graph():
    graph = PoseGraph(2)
    graph.add_poses(np.zeros((2, 3)))
    graph.add_edge(0, 1, [1.0, 0.0, 0.0], np.diag([2.0, 2.0, 2.0]))
    return graph


def test_two_node_example_is_singular_until_a_pose_is_fixed():
    graph = two_node_graph()
    _, h, _ = assemble(graph, np.array([False, False]))
    x_block = h[np.ix_([0, 3], [0, 3])]  # the x coordinate of both poses
    assert np.allclose(x_block, [[2.0, -2.0], [-2.0, 2.0]])
    assert np.linalg.matrix_rank(h) < h.shape[0]
    pattern, h_fixed, grad = assemble(graph, np.array([True, False]))
    assert h_fixed.shape == (3, 3)
    solver = ScipyCholesky()
    solver.analyze(pattern)
    solver.factorize(pattern_data(pattern, h_fixed))
    dx = expand_step(pattern, solver.solve(-grad), 2)
    assert np.allclose(dx[:, 0], [0.0, 1.0])
    assert np.allclose(dx[:, 1:], 0.0)


def pattern_data(pattern, dense):
    rows = pattern.indices
    cols = np.repeat(np.arange(pattern.num_vars), np.diff(pattern.indptr))
    return dense[rows, cols]


def dense_normal_equations(graph, fixed):
    e, a, b = linearize(graph)
    d = graph.tangent_size
    n = graph.num_poses
    jac = np.zeros((graph.num_edges * d, n * d))
    for k, (i, j) in enumerate(zip(graph.edge_i, graph.edge_j, strict=True)):
        jac[k * d:(k + 1) * d, i * d:(i + 1) * d] += a[k]
        jac[k * d:(k + 1) * d, j * d:(j + 1) * d] += b[k]
    omega = np.zeros((graph.num_edges * d,) * 2)
    for k in range(graph.num_edges):
        omega[k * d:(k + 1) * d, k * d:(k + 1) * d] = graph.information[k]
    keep = np.repeat(~fixed, d)
    h = jac.T @ omega @ jac
    g = jac.T @ omega @ e.reshape(-1)
    return h[np.ix_(keep, keep)], g[keep]


def test_assembly_matches_dense_products_with_fixed_subsets():
    for scenario in ("manhattan", "helix"):
        graph = simulate(SimulationConfig(scenario=scenario, num_poses=40, seed=5)).graph
        rng = np.random.default_rng(0)
        for _ in range(3):
            fixed = rng.random(graph.num_poses) < 0.3
            fixed[0] = True
            _, h, g = assemble(graph, fixed)
            h_ref, g_ref = dense_normal_equations(graph, fixed)
            assert np.allclose(h, h_ref, rtol=1e-10, atol=1e-8)
            assert np.allclose(g, g_ref, rtol=1e-10, atol=1e-8)


def test_linear_solvers_agree():
    graph = simulate(SimulationConfig(num_poses=60, seed=2)).graph
    fixed = np.zeros(graph.num_poses, bool)
    fixed[0] = True
    pattern, h, g = assemble(graph, fixed)
    names = ["scipy"] + (["cholmod"] if cholmod_available() else [])
    for name in names:
        solver = make_linear_solver(name)
        solver.analyze(pattern)
        solver.factorize(pattern_data(pattern, h))
        assert np.allclose(h @ solver.solve(g), g, atol=1e-8), name
        two = solver.solve(np.stack([g, 2 * g], 1))
        assert np.allclose(two[:, 1], 2 * two[:, 0])
