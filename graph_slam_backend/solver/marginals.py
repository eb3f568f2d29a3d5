"""Marginal and relative covariances of poses, recovered from ``H`` without a dense inverse.

``H`` is the information matrix of the poses at the linearization point (the graph's current
estimate, normally the optimum). The marginal covariance of pose ``k`` is the ``(k, k)`` block
of ``H^-1`` with the gauge fixed; it is obtained from one sparse factorization and ``d``
solves per pose (a block of columns of ``H^-1``), never by inverting ``H``. Covariances are in
the tangent parameterization of :mod:`graph_slam_backend.geometry.conventions`; for 3D the
rotation part is over the quaternion vector part (see
:mod:`graph_slam_backend.noise.information` to convert to a ROS covariance).
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.graph.pose_graph import GraphError, PoseGraph
from graph_slam_backend.solver.linear_solvers import make_linear_solver
from graph_slam_backend.solver.linear_system import build_pattern, hessian_values
from graph_slam_backend.solver.optimizer import gauge_fixed
from graph_slam_backend.solver.reach_solve import reach_grams
from graph_slam_backend.solver.residuals import linearize

_BATCH_POSES = 256
"""Poses whose columns of ``H^-1`` are solved for at once (bounds the dense right side)."""

_BATCH_ENTRIES = 4_000_000
"""Most entries of the dense right side of one solve in :func:`pair_covariances`."""


def _factorized_information(graph: PoseGraph, fixed: np.ndarray, linear_solver: str):
    pattern = build_pattern(graph.edge_i, graph.edge_j, fixed, graph.tangent_size)
    _, a, b = linearize(graph)
    h_data = hessian_values(pattern, a, b, graph.information)  # H alone: no gradient needed
    solver = make_linear_solver(linear_solver)
    solver.analyze(pattern)
    solver.factorize(h_data)
    return pattern, solver


def _blocks_of_inverse(pattern, solver, indices: np.ndarray, d: int) -> np.ndarray:
    """Return the diagonal blocks ``(K, d, d)`` of ``H^-1`` for free poses ``indices``."""
    out = np.empty((indices.shape[0], d, d))
    for start in range(0, indices.shape[0], _BATCH_POSES):
        chunk = indices[start:start + _BATCH_POSES]
        cols = (pattern.slot[chunk][:, None] * d + np.arange(d)).reshape(-1)
        rhs = np.zeros((pattern.num_vars, cols.shape[0]))
        rhs[cols, np.arange(cols.shape[0])] = 1.0
        x = solver.solve(rhs)
        picked = x[cols].reshape(chunk.shape[0], d, chunk.shape[0], d)
        k = np.arange(chunk.shape[0])
        block = picked[k, :, k, :]
        out[start:start + chunk.shape[0]] = 0.5 * (block + np.swapaxes(block, 1, 2))
    return out


def marginal_covariances(graph: PoseGraph, indices, linear_solver: str = "auto") -> np.ndarray:
    """Return the marginal covariances ``(K, d, d)`` of poses at the graph's estimate.

    The gauge is the graph's fixed poses (the first pose when none is fixed); a fixed pose has
    a zero covariance.

    Parameters
    ----------
    graph : PoseGraph
        The graph, linearized at its current poses.
    indices : array_like of int
        Internal pose indices.
    linear_solver : str
        See :func:`graph_slam_backend.solver.linear_solvers.make_linear_solver`.

    Returns
    -------
    np.ndarray
        Covariance blocks in the tangent parameterization.

    """
    indices = np.asarray(indices, np.int64).reshape(-1)
    _check_indices(graph, indices)
    fixed = gauge_fixed(graph)
    d = graph.tangent_size
    out = np.zeros((indices.shape[0], d, d))
    free = ~fixed[indices]
    if free.any():
        pattern, solver = _factorized_information(graph, fixed, linear_solver)
        out[free] = _blocks_of_inverse(pattern, solver, indices[free], d)
    return out


def pair_covariances(graph: PoseGraph, pose_i, pose_j, linear_solver: str = "auto"
                     ) -> np.ndarray:
    """Return the joint marginal covariances ``(K, 2d, 2d)`` of pose pairs at the estimate.

    Block ``[[S_ii, S_ij], [S_ji, S_jj]]`` of ``H^-1`` for each pair ``(pose_i[k],
    pose_j[k])``, from one factorization; the gauge is the graph's fixed poses (the first
    one when none is fixed), whose rows and columns are zero.  A function of two poses'
    relative pose (an edge error between them, say) has a gauge-independent covariance.
    """
    pose_i = np.asarray(pose_i, np.int64).reshape(-1)
    pose_j = np.asarray(pose_j, np.int64).reshape(-1)
    _check_indices(graph, np.concatenate([pose_i, pose_j]))
    d = graph.tangent_size
    out = np.zeros((pose_i.size, 2 * d, 2 * d))
    fixed = gauge_fixed(graph)
    if not pose_i.size or fixed.all():
        return out
    pattern, solver = _factorized_information(graph, fixed, linear_solver)
    per_chunk = max(1, _BATCH_ENTRIES // (2 * d * max(pattern.num_vars, 1)))
    for start in range(0, pose_i.size, per_chunk):
        both = np.stack([pose_i[start:start + per_chunk], pose_j[start:start + per_chunk]], 1)
        slot = pattern.slot[both]  # (k, 2), -1 for a fixed pose
        cols = (np.maximum(slot, 0)[..., None] * d + np.arange(d)).reshape(-1)
        live = np.repeat((slot >= 0).reshape(-1), d)
        rhs = np.zeros((pattern.num_vars, cols.size))
        rhs[cols[live], np.flatnonzero(live)] = 1.0
        x = solver.solve(rhs)
        k = both.shape[0]
        picked = x[cols].reshape(k, 2 * d, k, 2 * d) * live.reshape(k, 2 * d)[:, :, None, None]
        block = picked[np.arange(k), :, np.arange(k), :] * live.reshape(k, 1, 2 * d)
        out[start:start + k] = 0.5 * (block + np.swapaxes(block, 1, 2))
    return out


def projected_pair_covariances(graph: PoseGraph, pose_i, pose_j, jac_i: np.ndarray,
                               jac_j: np.ndarray, linear_solver: str = "auto") -> np.ndarray:
    """Return ``J S J^T`` ``(K, d, d)`` of pose pairs, ``J = [jac_i  jac_j]``, at the estimate.

    ``S`` is :func:`pair_covariances`'s joint block, never formed: ``J S J^T = W^T H^-1 W``
    with ``W`` (``n x d`` per pair) holding ``jac_i^T`` at pose ``i``'s rows and ``jac_j^T``
    at ``j``'s (fixed poses' rows dropped), so ``d`` right sides per pair, not ``2 d``.  With
    CHOLMOD (``P H P^T = L L^T``) it is ``Y^T Y``, ``Y = L^-1 P W``, a forward solve over
    each pair's elimination-tree reach only (:mod:`~graph_slam_backend.solver.reach_solve`);
    with scipy's solver ``W^T (H^-1 W)``, ``d`` whole solves per pair.
    """
    pose_i = np.asarray(pose_i, np.int64).reshape(-1)
    pose_j = np.asarray(pose_j, np.int64).reshape(-1)
    _check_indices(graph, np.concatenate([pose_i, pose_j]))
    d = graph.tangent_size
    k_all = pose_i.size
    out = np.zeros((k_all, d, d))
    fixed = gauge_fixed(graph)
    if not k_all or fixed.all():
        return out
    jac = np.stack([np.asarray(jac_i, float), np.asarray(jac_j, float)], 1)  # (K, 2, d, d)
    pattern, solver = _factorized_information(graph, fixed, linear_solver)
    slot = pattern.slot[np.stack([pose_i, pose_j], 1)]  # (K, 2), -1 for a fixed pose
    if hasattr(solver, "lower_factor"):
        variables = np.where(slot[..., None] >= 0, slot[..., None] * d + np.arange(d), -1)
        values = np.swapaxes(jac, 2, 3).reshape(k_all, 2 * d, d)  # W's rows: jac^T
        try:
            block = reach_grams(solver.lower_factor(), variables.reshape(k_all, 2 * d), values)
        except ValueError:  # not a factor's pattern: the whole solves (a new factorization)
            pattern, solver = _factorized_information(graph, fixed, linear_solver)
        else:
            return 0.5 * (block + np.swapaxes(block, 1, 2))
    per_chunk = max(1, _BATCH_ENTRIES // (d * max(pattern.num_vars, 1)))
    for start in range(0, k_all, per_chunk):
        stop = min(start + per_chunk, k_all)
        k = stop - start
        pair, end = np.nonzero(slot[start:stop] >= 0)
        rows = slot[start + pair, end][:, None, None] * d + np.arange(d)[None, :, None]
        cols = pair[:, None, None] * d + np.arange(d)[None, None, :]
        w = np.zeros((pattern.num_vars, k * d))
        # W[(pose, r), (pair, c)] = jac[pair, end][c, r]
        np.add.at(w, (rows, cols), np.swapaxes(jac[start + pair, end], 1, 2))
        x = solver.solve(w).reshape(-1, k, d)
        block = np.einsum("rkc,rke->kce", w.reshape(-1, k, d), x, optimize=True)
        out[start:stop] = 0.5 * (block + np.swapaxes(block, 1, 2))
    return out


def relative_covariance(graph: PoseGraph, i: int, j: int, linear_solver: str = "auto"
                        ) -> np.ndarray:
    """Return the covariance ``(d, d)`` of pose ``j`` relative to pose ``i``.

    The rows and columns of pose ``i`` are suppressed from ``H`` (``i`` becomes the gauge,
    replacing the automatic first-pose gauge); the result is the ``(j, j)`` block of the inverse
    of what remains. Poses the graph itself holds fixed stay fixed.
    """
    _check_indices(graph, np.array([i, j]))
    if i == j:
        raise GraphError("relative covariance of a pose to itself")
    fixed = graph.fixed.copy()
    fixed[i] = True
    if fixed[j]:
        return np.zeros((graph.tangent_size, graph.tangent_size))
    pattern, solver = _factorized_information(graph, fixed, linear_solver)
    return _blocks_of_inverse(pattern, solver, np.array([j]), graph.tangent_size)[0]


def _check_indices(graph: PoseGraph, indices: np.ndarray) -> None:
    if indices.size and (indices.min() < 0 or indices.max() >= graph.num_poses):
        raise GraphError(f"pose index out of range 0..{graph.num_poses - 1}")
