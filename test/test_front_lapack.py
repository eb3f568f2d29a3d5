"""The partial Cholesky of a clique's front (LAPACK in place) against a dense reference.

Two implementations, side by side: the compiled loops' (``loops``, ``tree_loops.pxi``:
scipy's LAPACK and BLAS through ``scipy.linalg.cython_lapack`` / ``cython_blas``, skipped
when the package was built without them) and the plain-Python reference's
(``tree_elimination``: ``scipy.linalg``). Both must give ``L11``, ``L21`` and the lower
triangle of ``U = F22 - L21 L21^T``, read from the lower triangle alone, say when ``F11`` is
not positive definite, and agree with each other to rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.solver import kernel_dispatch, tree_elimination
from graph_slam_backend.solver.incremental import IncrementalSmoother
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2

COMPILED = kernel_dispatch.load_compiled()[0]
NOT_BUILT = ("the compiled loops were not built with the package (no Cython or no C compiler "
             "at build time): only the reference is tested")
IMPLEMENTATIONS = [
    pytest.param(tree_elimination.partial_cholesky, id="reference"),
    pytest.param(getattr(COMPILED, "partial_cholesky", None), id="compiled",
                 marks=pytest.mark.skipif(COMPILED is None, reason=NOT_BUILT)),
]


def _front(f: int, s: int, seed: int) -> np.ndarray:
    """Return a positive definite ``(f+s)^2`` front with junk above the diagonal."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(f + s, f + s + 3))
    full = a @ a.T
    return np.tril(full) + np.triu(rng.normal(size=full.shape), 1), full


def _reference(full: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    l11 = np.linalg.cholesky(full[:f, :f])
    l21 = np.linalg.solve(l11, full[:f, f:]).T
    return l11, l21, full[f:, f:] - l21 @ l21.T


@pytest.mark.parametrize("partial_cholesky", IMPLEMENTATIONS)
@pytest.mark.parametrize(("f", "s"), [(3, 0), (6, 9), (18, 40), (1, 5)])
def test_partial_cholesky_matches_the_dense_factorization(partial_cholesky, f: int, s: int):
    junk, full = _front(f, s, seed=f + s)
    buf = junk.reshape(-1).copy()
    assert partial_cholesky(buf, f, s) == 0
    out = buf.reshape(f + s, f + s)
    l11, l21, update = _reference(full, f)
    np.testing.assert_allclose(np.tril(out[:f, :f]), l11, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(out[f:, :f], l21, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.tril(out[f:, f:]), np.tril(update), rtol=1e-9, atol=1e-9)
    # the upper triangle is neither read nor written
    np.testing.assert_array_equal(np.triu(out, 1), np.triu(junk, 1))


@pytest.mark.parametrize("partial_cholesky", IMPLEMENTATIONS)
def test_partial_cholesky_reports_a_front_that_is_not_positive_definite(partial_cholesky):
    junk, full = _front(6, 6, seed=1)
    junk[2, 2] = -1.0
    assert partial_cholesky(junk.reshape(-1).copy(), 6, 6) != 0


@pytest.mark.skipif(COMPILED is None, reason=NOT_BUILT)
def test_the_compiled_and_the_reference_factorization_give_the_same_front() -> None:
    junk, _ = _front(5, 7, seed=4)
    reference, fast = junk.reshape(-1).copy(), junk.reshape(-1).copy()
    assert tree_elimination.partial_cholesky(reference, 5, 7) == 0
    assert COMPILED.partial_cholesky(fast, 5, 7) == 0
    np.testing.assert_allclose(fast, reference, rtol=1e-10, atol=1e-10)


def test_the_smoother_reaches_the_batch_optimum_with_the_reference_loops() -> None:
    graph = simulate(SimulationConfig(scenario="manhattan", num_poses=60, seed=2)).graph
    with kernel_dispatch.using_kernels("numpy"):
        sm = IncrementalSmoother(2)
        assert sm.tree.kernels["factor_cliques"] is tree_elimination.factor_cliques
        sm.add_poses(graph.poses, np.arange(graph.num_poses) == 0)  # the first fixed, as batch
        sm.add_edges(graph.edge_i, graph.edge_j, graph.measurements, graph.information,
                     graph.edge_kind)
        sm.update()
        sm.refine(relative_tolerance=1e-12)
        batch = optimize(graph, SolverConfig(relative_tolerance=1e-12))
        ours = chi2(graph, sm.estimate())
    assert abs(ours - batch.chi2_final) <= 1e-6 * batch.chi2_final
