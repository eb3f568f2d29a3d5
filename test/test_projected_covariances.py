"""``J S J^T`` of the innovation test without ``S``: equal to the reference's, 2D and 3D.

* :func:`~graph_slam_backend.solver.marginals.projected_pair_covariances` (``W^T H^-1 W``;
  with CHOLMOD ``Y^T Y`` over each pair's elimination-tree reach, with scipy's solver
  ``d`` whole solves per pair) equals ``J S J^T`` with ``S`` from
  :func:`~graph_slam_backend.solver.marginals.pair_covariances`, to rounding: pairs with a
  fixed (gauge) pose, a pose fixed in the middle, closures whose error turns by nearly
  ``pi`` (the Jacobians far from the identity).
* :func:`~graph_slam_backend.solver.innovation.innovation_distances` gives the same
  distances with ``S`` given and without.
* :mod:`~graph_slam_backend.solver.reach_solve`'s reach is closed upwards and holds every
  row of its columns of ``L``.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_incremental_smoother import _graph

from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.solver.innovation import innovation_distances
from graph_slam_backend.solver.linear_solvers import cholmod_available
from graph_slam_backend.solver.marginals import (
    _factorized_information,
    pair_covariances,
    projected_pair_covariances,
)
from graph_slam_backend.solver.optimizer import gauge_fixed
from graph_slam_backend.solver.residuals import edge_terms

SOLVERS = ["scipy"] + (["cholmod"] if cholmod_available() else [])


def _case(dim: int, turn: float = 0.0, fix_middle: bool = False
          ) -> tuple[PoseGraph, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The graph without its closures; the closures' ends, measurements, information."""
    graph = _graph(dim)
    closures = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    assert closures.size >= 8
    i, j = graph.edge_i[closures].copy(), graph.edge_j[closures].copy()
    z, info = graph.measurements[closures].copy(), graph.information[closures].copy()
    # a pair with the gauge pose, and the closures' measurements turned (errors near pi)
    i[0] = 0
    if turn:
        rot = (np.array([0.0, 0.0, turn]) if dim == 2   # about z (3D: x y z qx qy qz qw)
               else np.array([0, 0, 0, 0, 0, np.sin(turn / 2), np.cos(turn / 2)]))
        z = group(dim).compose(z, np.broadcast_to(rot, z.shape))
    without = graph.copy()
    without.remove_edges(closures)
    if fix_middle:
        without.set_fixed(np.array([0, without.num_poses // 2]))
    return without, i, j, z, info


def _reference(graph: PoseGraph, i, j, a, b, solver: str) -> np.ndarray:  # noqa: ANN001
    jac = np.concatenate([a, b], axis=2)
    return jac @ pair_covariances(graph, i, j, solver) @ np.swapaxes(jac, 1, 2)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("turn,fix_middle", [(0.0, False), (np.pi - 1e-3, False),
                                             (0.0, True)])
def test_projected_equals_the_reference(dim: int, solver: str, turn: float,
                                        fix_middle: bool) -> None:
    graph, i, j, z, info = _case(dim, turn, fix_middle)
    _, a, b = edge_terms(dim, graph.poses, i, j, z, True)
    got = projected_pair_covariances(graph, i, j, a, b, solver)
    ref = _reference(graph, i, j, a, b, solver)
    scale = np.abs(ref).max(axis=(1, 2), keepdims=True)
    both_fixed = graph.fixed[i] & graph.fixed[j]  # nothing moves: zero
    assert np.all(scale[both_fixed] == 0) and np.all(got[both_fixed] == 0)
    live = ~both_fixed
    np.testing.assert_allclose(got[live] / scale[live], ref[live] / scale[live], rtol=0,
                               atol=1e-10)
    assert np.all(np.linalg.eigvalsh(got[live]) > 0)


@pytest.mark.parametrize("dim", [2, 3])
def test_distances_with_and_without_the_joint_block(dim: int) -> None:
    graph, i, j, z, info = _case(dim, np.pi - 1e-2)
    joint = pair_covariances(graph, i, j)
    given = innovation_distances(graph, graph.poses, i, j, z, info, joint)
    taken = innovation_distances(graph, graph.poses, i, j, z, info)
    np.testing.assert_allclose(taken, given, rtol=1e-9)


@pytest.mark.skipif(not cholmod_available(), reason="CHOLMOD (cvxopt) not installed")
@pytest.mark.parametrize("dim", [2, 3])
def test_the_reach_is_closed_upwards(dim: int) -> None:
    graph, i, j, _, _ = _case(dim)
    _, solver = _factorized_information(graph, gauge_fixed(graph), "cholmod")
    factor = solver.lower_factor()
    n = factor.parent.size
    assert np.array_equal(np.sort(factor.position), np.arange(n))
    rows = factor.position[np.arange(0, n, max(1, n // 40))]
    who, reach = factor.reach(rows, np.arange(rows.size))
    for k in range(rows.size):
        mine = set(reach[who == k].tolist())
        c = int(rows[k])
        while c >= 0:  # every ancestor is in, and every row of every column in it
            assert c in mine
            c = int(factor.parent[c])
        for col in mine:
            assert set(factor.indices[factor.indptr[col]:factor.indptr[col + 1]]) <= mine
