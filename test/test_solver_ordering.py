"""One fill-reducing ordering per structure, computed on the poses and shared by every stage."""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.solver import kernel_dispatch, ordering
from graph_slam_backend.solver.initialization import chordal_initialization, chordal_stage
from graph_slam_backend.solver.linear_solvers import (
    CholmodCholesky,
    cholmod_available,
    make_linear_solver,
)
from graph_slam_backend.solver.linear_system import (
    block_structure,
    build_pattern,
    edge_blocks,
    expand_pattern,
    fill,
)
from graph_slam_backend.solver.optimizer import SolverConfig, gauge_fixed, optimize
from graph_slam_backend.solver.ordering import expand_ordering, node_ordering
from graph_slam_backend.solver.residuals import linearize

SOLVERS = ["scipy"] + (["cholmod"] if cholmod_available() else [])
METHODS = ["mmd"] + (["amd"] if cholmod_available() else [])


def _system(graph):
    fixed = gauge_fixed(graph)
    blocks = block_structure(graph.edge_i, graph.edge_j, fixed)
    pattern = expand_pattern(blocks, graph.tangent_size)
    errors, a, b = linearize(graph)
    h_data, grad = fill(pattern, *edge_blocks(a, b, graph.information, errors))
    return blocks, pattern, h_data, grad


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_expanded_pattern_is_the_direct_one(scenario):
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=150, seed=1)).graph
    fixed = gauge_fixed(graph)
    fixed[7] = True
    blocks = block_structure(graph.edge_i, graph.edge_j, fixed)
    for d in (2, 3, 6):
        direct = build_pattern(graph.edge_i, graph.edge_j, fixed, d)
        expanded = expand_pattern(blocks, d)
        for name in ("indptr", "indices", "entry_position", "diagonal_position",
                     "gradient_position"):
            assert np.array_equal(getattr(direct, name), getattr(expanded, name)), (d, name)


@pytest.mark.parametrize("method", METHODS)
def test_node_ordering_is_a_permutation_that_keeps_poses_together(method):
    graph = simulate(SimulationConfig(num_poses=200, seed=2)).graph
    blocks, *_ = _system(graph)
    order = node_ordering(blocks, method)
    assert np.array_equal(np.sort(order), np.arange(blocks.num_free))
    scalar = expand_ordering(order, 3)
    assert np.array_equal(scalar[:3] // 3, [order[0]] * 3)
    assert np.array_equal(np.sort(scalar), np.arange(3 * blocks.num_free))
    with pytest.raises(ValueError):
        node_ordering(blocks, "rcm")


@pytest.mark.parametrize("name", SOLVERS)
@pytest.mark.parametrize("method", METHODS)
def test_solvers_with_a_given_ordering_solve_the_system(name, method):
    graph = simulate(SimulationConfig(scenario="helix", num_poses=120, seed=3)).graph
    blocks, pattern, h_data, grad = _system(graph)
    solver = make_linear_solver(name)
    solver.analyze(pattern, expand_ordering(node_ordering(blocks, method), 6))
    solver.factorize(h_data)
    x = solver.solve(-grad)
    assert np.allclose(pattern.to_csc(h_data) @ x, -grad, atol=1e-8 * np.abs(grad).max())


@pytest.mark.skipif(not cholmod_available(), reason="cvxopt not installed")
def test_cholmod_matrix_is_the_lower_triangle_in_the_order_given():
    import cvxopt.cholmod

    graph = simulate(SimulationConfig(num_poses=150, seed=4)).graph
    blocks, pattern, h_data, _ = _system(graph)
    solver = CholmodCholesky()
    solver.analyze(pattern, expand_ordering(node_ordering(blocks), 3))
    assert "nmethods" not in cvxopt.cholmod.options  # the option does not leak
    colptr, rowind, _ = solver._matrix.CCS
    cols = np.repeat(np.arange(pattern.num_vars), np.diff(pattern.indptr))
    lower = pattern.indices >= cols
    assert np.array_equal(np.asarray(rowind).ravel(), pattern.indices[lower])
    assert np.array_equal(np.diff(np.asarray(colptr).ravel()),
                          np.bincount(cols[lower], minlength=pattern.num_vars))


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_chordal_stage_with_the_shared_ordering_equals_its_own(scenario):
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=200, seed=5)).graph
    fixed = gauge_fixed(graph)
    blocks = block_structure(graph.edge_i, graph.edge_j, fixed)
    solver = make_linear_solver("auto")
    shared = chordal_stage(graph, fixed, solver, blocks, node_ordering(blocks, "mmd"))
    with_shared = chordal_initialization(graph, fixed, solver, shared)
    alone = chordal_initialization(graph, fixed, make_linear_solver("auto"))
    assert np.allclose(with_shared, alone, atol=1e-9)


@pytest.mark.skipif(not cholmod_available(), reason="cvxopt not installed")
@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_scipy_and_cholmod_reach_the_same_chi2(scenario):
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=300, seed=6)).graph
    ours = [optimize(graph, SolverConfig(linear_solver=name)) for name in ("scipy", "cholmod")]
    assert ours[0].initialization == ours[1].initialization
    assert ours[0].chi2_final == pytest.approx(ours[1].chi2_final, rel=1e-9)


@pytest.mark.parametrize("mode", ["numpy", "compiled"])
def test_lower_pattern_is_the_triplet_constructors_and_gives_the_same_amd(mode):
    """Both twins give cvxopt's own CSC of repeated pairs, and AMD the triplets' order."""
    if mode == "compiled" and kernel_dispatch.load_compiled()[0] is None:
        pytest.skip("the compiled loops were not built with the package")
    cvxopt = pytest.importorskip("cvxopt")
    amd = pytest.importorskip("cvxopt.amd")

    rng = np.random.default_rng(3)
    with kernel_dispatch.using_kernels(mode):
        for _ in range(60):
            n = int(rng.integers(1, 40))
            a, b = rng.integers(0, n, (2, int(rng.integers(1, 200))))
            rows, cols = np.maximum(a, b), np.minimum(a, b)  # repeats and the diagonal too
            indptr, indices = ordering.lower_pattern(n, rows, cols)
            ref = cvxopt.spmatrix(1.0, cvxopt.matrix(rows), cvxopt.matrix(cols), (n, n))
            assert list(indptr) == list(ref.CCS[0]) and list(indices) == list(ref.CCS[1])
            expected = np.asarray(amd.order(ref, uplo="L")).reshape(-1)
            np.testing.assert_array_equal(ordering._amd(n, rows, cols), expected)
        assert ordering.lower_pattern(5, np.zeros(0, np.int64), np.zeros(0, np.int64))[0].tolist() \
            == [0] * 6
        with pytest.raises(ValueError):
            ordering.lower_pattern(3, np.array([3]), np.array([0]))
