"""Pair covariances from the Bayes tree against a fresh factorization (the reference).

* The tree's joint covariances of held pose pairs equal ``pair_covariances`` of the
  smoother's graph at its linearization points, to rounding (2D and 3D, with loops, a pair
  with a fixed end).
* Keyframes added since the last update, hung from the tree through their odometry, give
  the reference's covariances of the graph without the new closures, also for pairs of
  two new poses.
* Where the tree cannot give them exactly, :func:`screen_pair_covariances` says so
  (``None``) and the screen takes the reference; the screen decides the same either way.
* The gate's innovation test after the solve takes the pairs of the smoother's own graph
  (closures disabled, updated without them) from its tree
  (:func:`smoother_pair_covariances`): the reference's at ``theta``; ``None`` while the tree
  is behind or an edge's kernel weight is not 1; a distance near a bound is the
  reference's.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_incremental_smoother import _graph, _prefix, _stream

from graph_slam_backend.backend.optimization import smoother_link as incremental_link
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.solver.consistency import screen_closures
from graph_slam_backend.solver.incremental import IncrementalSmoother
from graph_slam_backend.solver.innovation import innovation_distances
from graph_slam_backend.solver.marginals import pair_covariances
from graph_slam_backend.solver.tree_marginals import (
    screen_pair_covariances,
    smoother_pair_covariances,
    tree_pair_covariances,
)

HELD = 130  # poses the smoother holds; the graph has 160


def _held(dim: int, graph: PoseGraph | None = None) -> IncrementalSmoother:
    sm = IncrementalSmoother(dim)
    _stream(_prefix(_graph(dim) if graph is None else graph, HELD), sm)
    return sm


def _at_theta(sm: IncrementalSmoother) -> PoseGraph:
    """The smoother's graph at its linearization points, its gauge fixed."""
    graph = sm.graph.copy()
    graph.set_poses(sm.theta)
    return graph


def _grown(sm: IncrementalSmoother, graph: PoseGraph) -> tuple[PoseGraph, np.ndarray]:
    """Return the smoother's graph plus ``graph``'s later poses and edges; and the closures.

    The held poses are at ``theta`` (the tree's linearization point), the new ones dead
    reckoned from the last of them; the new closures are the new edges that are not odometry.
    """
    out = _at_theta(sm)
    lie = group(graph.dim)
    poses = [sm.theta[-1]]
    for v in range(HELD, graph.num_poses):
        k = np.flatnonzero((graph.edge_i == v - 1) & (graph.edge_j == v))[0]
        poses.append(lie.compose(poses[-1][None], graph.measurements[k][None])[0])
    out.add_poses(np.array(poses[1:]))
    sel = np.flatnonzero(np.maximum(graph.edge_i, graph.edge_j) >= HELD)
    new = out.add_edges(graph.edge_i[sel], graph.edge_j[sel], graph.measurements[sel],
                        graph.information[sel], graph.edge_kind[sel])
    return out, new[graph.edge_kind[sel] == EdgeKind.LOOP_CLOSURE]


def _reference(graph: PoseGraph, closures: np.ndarray, pose_i, pose_j) -> np.ndarray:  # noqa: ANN001
    without = graph.copy()
    without.remove_edges(closures)
    return pair_covariances(without, pose_i, pose_j)


@pytest.mark.parametrize("dim", [2, 3])
def test_tree_pairs_equal_the_fresh_factorization(dim: int) -> None:
    sm = _held(dim)
    rng = np.random.default_rng(1)
    pose_i = np.append(rng.integers(1, HELD, 30), [0, 7])  # pose 0: fixed (the gauge)
    pose_j = np.append(rng.integers(1, HELD, 30), [HELD - 1, 0])
    tree = tree_pair_covariances(sm.tree, sm.fixed, pose_i, pose_j)
    reference = pair_covariances(_at_theta(sm), pose_i, pose_j)
    scale = np.abs(reference).max()
    np.testing.assert_allclose(tree, reference, rtol=0, atol=1e-10 * scale)
    d = sm.d
    assert not tree[-2, :d].any() and not tree[-1, d:].any()  # the fixed end
    assert np.abs(tree[-1, :d, :d]).max() > 0


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("new_pairs", [True, False])
def test_new_poses_hang_from_the_tree_exactly(dim: int, new_pairs: bool) -> None:
    graph = _graph(dim)
    sm = _held(dim, graph)
    grown, closures = _grown(sm, graph)
    assert closures.size and (grown.edge_j[closures] >= HELD).all()
    pose_i = np.append(grown.edge_i[closures], [0, 3])
    pose_j = np.append(grown.edge_j[closures], [grown.num_poses - 1, HELD - 1])
    if new_pairs:  # both ends new: their own noise is correlated along the chain
        pose_i = np.append(pose_i, [HELD, HELD + 20, grown.num_poses - 1])
        pose_j = np.append(pose_j, [grown.num_poses - 1, HELD + 5, HELD + 1])
    else:
        assert (pose_i < HELD).all()
    tree = screen_pair_covariances(sm, grown, closures, pose_i, pose_j)
    assert tree is not None
    reference = _reference(grown, closures, pose_i, pose_j)
    np.testing.assert_allclose(tree, reference, rtol=0, atol=1e-10 * np.abs(reference).max())


def test_what_the_tree_cannot_give_is_left_to_the_reference() -> None:
    graph = _graph(2)
    sm = _held(2, graph)
    grown, closures = _grown(sm, graph)
    ends = grown.edge_i[closures], grown.edge_j[closures]
    assert screen_pair_covariances(sm, grown, closures, *ends) is not None
    held_closure = np.flatnonzero(sm.graph.edge_kind == EdgeKind.LOOP_CLOSURE)[:1]
    assert screen_pair_covariances(sm, grown, np.append(closures, held_closure), *ends) is None
    between_old = grown.copy()  # a new edge between two held poses changes their marginals
    between_old.add_edges([2], [40], grown.measurements[:1], grown.information[:1],
                          [EdgeKind.ODOMETRY])
    assert screen_pair_covariances(sm, between_old, closures, *ends) is None
    sm.remove_edges(held_closure)  # not re-eliminated yet: the tree is behind
    assert screen_pair_covariances(sm, grown, closures, *ends) is None


@pytest.mark.parametrize("dim", [2, 3])
def test_the_screen_decides_the_same_from_the_tree(dim: int) -> None:
    graph = _graph(dim)
    sm = _held(dim, graph)
    grown, closures = _grown(sm, graph)
    # wrong closures to the new poses: the pairs of true ones, measured 3 m off
    lie = group(dim)
    offset = np.zeros((closures.size, lie.TANGENT_SIZE))
    offset[:, 0] = 3.0
    wrong = grown.add_edges(grown.edge_i[closures], grown.edge_j[closures],
                            lie.retract(grown.measurements[closures], offset),
                            grown.information[closures],
                            np.full(closures.size, EdgeKind.LOOP_CLOSURE))
    candidates = np.concatenate([closures, wrong])
    reference = screen_closures(grown, candidates, 2.0)
    tree = screen_closures(grown, candidates, 2.0, smoother=sm)
    assert np.isin(reference[0], wrong).all() and reference[0].size > wrong.size // 2
    np.testing.assert_array_equal(tree[0], reference[0])
    np.testing.assert_allclose(tree[1], reference[1], rtol=1e-8)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_gate_verify_takes_the_smoothers_own_pairs(dim: int) -> None:
    sm = _held(dim)
    closures = np.flatnonzero(sm.graph.edge_kind == EdgeKind.LOOP_CLOSURE)[::4]
    assert closures.size >= 2
    sm.set_enabled(closures, False)
    assert smoother_pair_covariances(sm, sm.graph.edge_i[closures],
                                     sm.graph.edge_j[closures]) is None  # the tree is behind
    sm.update()  # the baseline: the smoother without them
    g = sm.graph
    taken = g.edge_i[closures], g.edge_j[closures], g.measurements[closures], \
        g.information[closures]
    tree = smoother_pair_covariances(sm, *taken[:2])
    without = _at_theta(sm)
    without.remove_edges(closures)
    reference = pair_covariances(without, *taken[:2])
    np.testing.assert_allclose(tree, reference, rtol=0, atol=1e-10 * np.abs(reference).max())
    # at the estimate (the reference's point) the distances differ by first order in delta
    exact = innovation_distances(incremental_link._enabled_graph(sm), sm.estimate(), *taken)
    from_tree = innovation_distances(sm.graph, sm.estimate(), *taken, tree)
    np.testing.assert_allclose(from_tree, exact, rtol=1e-2)
    for max_error in (float(np.median(exact)), 1e3 * float(exact.max())):
        got = incremental_link._verify_distances(sm, taken, max_error)
        bounds = max_error * np.array([incremental_link.UNSURE[0], 1.0,
                                       incremental_link.UNSURE[1]])
        near = (np.abs(from_tree[:, None] / bounds - 1.0)
                < incremental_link.VERIFY_GUARD).any()
        np.testing.assert_array_equal(got, exact if near else from_tree)
    sm.weights[np.flatnonzero(sm.enabled)[:1]] = 0.5  # a down-weighted edge: not the reference's
    assert smoother_pair_covariances(sm, *taken[:2]) is None
