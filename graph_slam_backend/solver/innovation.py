"""Innovation test of loop closures: a closure's error against the map's uncertainty and its own.

    D = e^T (Omega^-1 + J S J^T)^-1 e,   e = t2v(Z^-1 X_i^-1 X_j),   J = [A  B]

``e`` is the closure's error at the estimate of the graph *without* it (normally that graph's
optimum), ``A, B`` its Jacobians there (:mod:`~graph_slam_backend.solver.residuals`), ``S``
the joint marginal covariance of ``x_i, x_j`` in that graph
(:func:`~graph_slam_backend.solver.marginals.pair_covariances`) and ``Omega`` the closure's
information.  To first order ``D`` is the rise of the least-squares optimum's chi2 when the
closure joins the graph at full weight, and for a correct closure with calibrated
covariances it is chi-square distributed with ``d`` (3 or 6) degrees of freedom, however
far the map has drifted since the closure's older pose: a long loop's first closure has a
large error ``e^T Omega e`` by nature, and a large ``S`` along with it.  A wrong closure
claims a place the map can refute: ``D`` is large.

:func:`innovation_distances` returns ``sqrt(D)`` (a Mahalanobis distance, the unit of the
consistency gate's ``max_error``).  One factorization of the graph's information per call
and ``J S J^T`` straight from it, never ``S``
(:func:`~graph_slam_backend.solver.marginals.projected_pair_covariances`: with CHOLMOD a
forward solve over each closure's elimination-tree reach), or ``J S J^T`` from the ``S``
the caller gives.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.marginals import projected_pair_covariances
from graph_slam_backend.solver.residuals import edge_terms

__all__ = ["innovation_distances"]


def innovation_distances(graph: PoseGraph, poses: np.ndarray, edge_i: np.ndarray,
                         edge_j: np.ndarray, measurements: np.ndarray,
                         information: np.ndarray, joint: np.ndarray | None = None
                         ) -> np.ndarray:
    """Return ``sqrt(D)`` (module docstring) of closures not in ``graph``, at ``poses``.

    Parameters
    ----------
    graph
        The graph without the closures; its information matrix is taken at ``poses``.
    poses
        ``(N, pose_size)`` estimate of ``graph`` (its optimum, for the test to mean what
        the module docstring says).
    edge_i, edge_j, measurements, information
        The closures, ``(K,)``, ``(K,)``, ``(K, pose_size)``, ``(K, d, d)``.
    joint
        ``S`` of the closures' pose pairs, ``(K, 2d, 2d)``, when the caller has it (the
        Bayes tree's, :mod:`~graph_slam_backend.solver.tree_marginals`); default: from a
        factorization of ``graph`` at ``poses``.

    Returns
    -------
    numpy.ndarray
        ``(K,)``; ``inf`` where the error or the covariance is not finite or not positive
        definite.
    """
    edge_i = np.asarray(edge_i, np.int64).reshape(-1)
    edge_j = np.asarray(edge_j, np.int64).reshape(-1)
    if not edge_i.size:
        return np.zeros(0)
    poses = np.asarray(poses, float)
    e, a, b = edge_terms(graph.dim, poses, edge_i, edge_j, np.asarray(measurements, float),
                         True)
    if joint is None:
        work = graph
        if not np.array_equal(graph.poses, poses):  # the marginals are taken at ``poses``
            work = graph.copy()
            work.set_poses(poses)
        spread = projected_pair_covariances(work, edge_i, edge_j, a, b)
    else:
        jac = np.concatenate([a, b], axis=2)  # (K, d, 2d)
        spread = jac @ joint @ np.swapaxes(jac, 1, 2)
    with np.errstate(invalid="ignore", over="ignore"):
        s = np.linalg.inv(np.asarray(information, float)) + spread
        s = 0.5 * (s + np.swapaxes(s, 1, 2))
        out = np.full(edge_i.size, np.inf)
        good = np.isfinite(s).all(axis=(1, 2)) & np.isfinite(e).all(axis=1)
        if good.any():
            eig_ok = np.linalg.eigvalsh(s[good]).min(axis=1) > 0
            idx = np.flatnonzero(good)[eig_ok]
            x = np.linalg.solve(s[idx], e[idx][..., None])[..., 0]
            out[idx] = np.sqrt(np.maximum(np.einsum("kd,kd->k", e[idx], x), 0.0))
    return out
