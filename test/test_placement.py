"""Placing new poses against the mapped part before an incremental update.

* :func:`place_new_poses` moves only the new poses, lowers the cost of their edges (the
  whole graph's by the drop it reports), and does nothing when no held pose is linked.
* In the smoother, an update places the poses added since the last one (none at the
  first update), reports the cost before the placement first, and still ends at the
  exact solution of the linear system; after refinement, the batch optimum.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.incremental import IncrementalSmoother, SmootherConfig
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.placement import place_new_poses
from graph_slam_backend.solver.residuals import chi2


def _graph(dim: int, num_poses: int = 120) -> PoseGraph:
    scenario = "manhattan" if dim == 2 else "helix"
    return simulate(SimulationConfig(scenario=scenario, num_poses=num_poses, seed=5)).graph


def _dead_reckoned(graph: PoseGraph, start: int, estimate: np.ndarray,
                   stop: int | None = None) -> np.ndarray:
    """Poses ``start..stop-1`` chained by the odometry from ``estimate[start - 1]``."""
    g = group(graph.dim)
    out = [estimate[start - 1]]
    for v in range(start, graph.num_poses if stop is None else stop):
        k = np.flatnonzero((graph.edge_i == v - 1) & (graph.edge_j == v))[0]
        out.append(g.compose(out[-1][None], graph.measurements[k][None])[0])
    return np.array(out[1:])


@pytest.mark.parametrize("dim", [2, 3])
def test_placement_moves_only_the_new_poses_and_lowers_the_cost(dim: int) -> None:
    graph = _graph(dim)
    old = 80
    batch = optimize(graph, SolverConfig())
    estimate = batch.poses.copy()
    estimate[old:] = _dead_reckoned(graph, old, batch.poses)
    start = graph.copy()
    start.set_poses(estimate)
    new = np.arange(old, graph.num_poses)
    placed, drop = place_new_poses(graph, estimate, new, RobustKernels(), 3)
    after = estimate.copy()
    after[new] = placed
    moved = graph.copy()
    moved.set_poses(after)
    assert drop > 0.0
    np.testing.assert_allclose(chi2(start) - chi2(moved), drop, rtol=1e-9)
    assert not np.array_equal(placed, estimate[new])
    # nothing is placed without a held pose to place against
    assert place_new_poses(graph, estimate, np.arange(1, graph.num_poses), RobustKernels(),
                           3) is not None  # pose 0 is fixed: held
    loose = graph.copy()
    loose.fixed[:] = False
    assert place_new_poses(loose, estimate, np.arange(graph.num_poses), RobustKernels(),
                           3) is None
    assert place_new_poses(graph, estimate, new, RobustKernels(), 0) is None


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("iterations", [0, 3])
def test_updates_report_the_cost_before_placing_and_stay_exact(dim: int,
                                                               iterations: int) -> None:
    graph = _graph(dim)
    sm = IncrementalSmoother(dim, SmootherConfig(place_iterations=iterations))
    newer = np.maximum(graph.edge_i, graph.edge_j)
    fixed = np.arange(graph.num_poses) == 0
    sm.add_poses(graph.poses[:1], fixed[:1])
    for start in range(1, graph.num_poses, 30):
        stop = min(start + 30, graph.num_poses)
        guesses = _dead_reckoned(graph, start, sm.estimate(), stop)
        sm.add_poses(guesses, fixed[start:stop])
        sel = np.flatnonzero((newer >= start) & (newer < stop))
        sm.add_edges(graph.edge_i[sel], graph.edge_j[sel], graph.measurements[sel],
                     graph.information[sel], graph.edge_kind[sel])
        before = sm.objective(sm.squared_errors(sm.estimate()))[0]
        report = sm.update()
        np.testing.assert_allclose(report.chi2_history[0], before, rtol=1e-9)
        assert report.placed == (stop - start if iterations and start > 1 else 0)
    report = sm.refine(relative_tolerance=1e-12)
    best = optimize(graph, SolverConfig(relative_tolerance=1e-12))
    assert abs(report.chi2 - best.chi2_final) <= 1e-6 * best.chi2_final
