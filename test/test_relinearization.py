"""What the incremental smoother relinearizes, and when it re-orders the whole tree.

* The relinearization test (:mod:`graph_slam_backend.solver.relinearization`): with
  ``translation_factor`` 1 it is iSAM2's, ``largest_components(delta) > threshold`` bit for
  bit; with a larger factor a translation step is compared with the factor times the
  threshold, a rotation step with the threshold.
* The premise: at fixed rotations a pose graph's cost is linear in the translations, so a
  translation step of a pose leaves the linear model exact (2D and 3D).
* The reorder check compares like with like: right after a whole re-elimination the tree's
  fill is what :func:`~graph_slam_backend.solver.incremental.fresh_fill` predicts (it used
  to count a different quantity, 3-27 times smaller, so every check re-eliminated all).
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.geometry import group
from graph_slam_backend.solver.incremental import IncrementalSmoother, fresh_fill
from graph_slam_backend.solver.relinearization import largest_components, over_threshold
from graph_slam_backend.solver.residuals import edge_terms
from graph_slam_backend.solver.smoother_config import SmootherConfig, UpdateReport


@pytest.mark.parametrize("dim", [2, 3])
def test_factor_one_is_the_single_threshold(dim: int) -> None:
    d = 3 if dim == 2 else 6
    delta = np.random.default_rng(dim).normal(0.0, 0.1, (500, d))
    delta[7, 1] = np.nan
    over, size = over_threshold(dim, delta, 0.1, 1.0)
    np.testing.assert_array_equal(size, largest_components(delta))
    np.testing.assert_array_equal(over, largest_components(delta) > 0.1)


@pytest.mark.parametrize("dim", [2, 3])
def test_translation_steps_are_held_to_the_factor(dim: int) -> None:
    d = 3 if dim == 2 else 6
    delta = np.zeros((4, d))
    delta[0, 0] = 0.25  # a translation between the threshold and 3x it: kept
    delta[1, dim - 1] = -0.35  # a translation over 3x: relinearized
    delta[2, dim] = 0.11  # a rotation over the threshold: relinearized
    delta[3, :dim] = 0.29  # every translation component under 3x: kept
    over, size = over_threshold(dim, delta, 0.1, 3.0)
    np.testing.assert_array_equal(over, [False, True, True, False])
    np.testing.assert_allclose(size, [0.25 / 3, 0.35 / 3, 0.11, 0.29 / 3])


@pytest.mark.parametrize("dim", [2, 3])
def test_a_translation_step_leaves_the_linear_model_exact(dim: int) -> None:
    graph = simulate(SimulationConfig(scenario="manhattan" if dim == 2 else "helix",
                                      num_poses=120, seed=5)).graph
    g = group(dim)
    d = g.TANGENT_SIZE
    rng = np.random.default_rng(0)
    step = np.zeros((graph.num_poses, d))
    step[:, :dim] = rng.normal(0.0, 2.0, (graph.num_poses, dim))  # metres, no rotation
    i, j, z = graph.edge_i, graph.edge_j, graph.measurements
    e0, a, b = edge_terms(dim, graph.poses, i, j, z, True)
    moved = edge_terms(dim, g.retract(graph.poses, step), i, j, z, False)[0]
    model = e0 + np.einsum("kab,kb->ka", a, step[i]) + np.einsum("kab,kb->ka", b, step[j])
    np.testing.assert_allclose(moved, model, atol=1e-9 * (1.0 + np.abs(e0).max()))


@pytest.mark.parametrize("dim", [2, 3])
def test_the_reorder_check_compares_the_trees_own_count(dim: int) -> None:
    graph = simulate(SimulationConfig(scenario="manhattan" if dim == 2 else "helix",
                                      num_poses=600, seed=2)).graph
    sm = IncrementalSmoother(dim, SmootherConfig())
    fixed = np.zeros(graph.num_poses, bool)
    fixed[0] = True
    sm.add_poses(graph.poses, fixed)
    sm.add_edges(graph.edge_i, graph.edge_j, graph.measurements, graph.information,
                 graph.edge_kind)
    sm._eliminate(UpdateReport(), full=True)
    fresh = fresh_fill(sm)
    assert abs(sm.tree.factor_entries - fresh) <= 0.1 * fresh
    assert sm.tree.factor_entries <= sm.config.reorder_ratio * fresh
