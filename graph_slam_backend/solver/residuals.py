"""Edge errors ``e_ij = t2v(Z_ij^-1 X_i^-1 X_j)`` and their analytic Jacobians, for all edges.

2D follows g2o's ``EDGE_SE2`` with component-wise increments; 3D follows g2o's
``EDGE_SE3:QUAT`` with right-multiplied increments whose rotation part is a quaternion vector
part (see :mod:`graph_slam_backend.geometry.conventions`). ``A`` is ``de/d(dx_i)``, ``B`` is
``de/d(dx_j)``, both at ``dx = 0``.

The graph-level functions (:func:`edge_errors`, :func:`linearize`, :func:`evaluate`,
:func:`weighted_squares`, :func:`retract`) run the compiled loops of
``edge_loops.pxi`` (:mod:`~graph_slam_backend.solver.loops`) when
:mod:`~graph_slam_backend.solver.kernel_dispatch` says they are in use; the numpy functions
here are the reference and the fallback (same results to rounding).
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.kernel_dispatch import compiled, kernel_floats, kernel_indices


def _se2_terms(xi: np.ndarray, xj: np.ndarray, z: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(e, c, s, dx, dy)``: errors and the terms their Jacobians reuse.

    ``c, s`` are the cosine and sine of ``theta_i + theta_z`` and ``(dx, dy) = t_j - t_i``;
    the error translation is ``R_z^T R_i^T (t_j - t_i) - R_z^T t_z``, fused into one pass.
    """
    ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
    c, s = ci * cz - si * sz, si * cz + ci * sz
    e = np.empty((z.shape[0], 3))
    e[:, 0] = c * dx + s * dy - (cz * z[:, 0] + sz * z[:, 1])
    e[:, 1] = -s * dx + c * dy - (-sz * z[:, 0] + cz * z[:, 1])
    e[:, 2] = se2.wrap_angle(xj[:, 2] - xi[:, 2] - z[:, 2])
    return e, c, s, dx, dy


def errors_se2(xi: np.ndarray, xj: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Return the ``EDGE_SE2`` errors, shape ``(M, 3)`` (fused formulas, no Jacobians)."""
    return _se2_terms(xi, xj, z)[0]


def linearize_se2(xi: np.ndarray, xj: np.ndarray, z: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return errors ``(M, 3)`` and Jacobians ``A, B`` ``(M, 3, 3)`` of ``EDGE_SE2`` edges."""
    e, c, s, dx, dy = _se2_terms(xi, xj, z)
    b = np.zeros((z.shape[0], 3, 3))
    b[:, 0, 0], b[:, 0, 1], b[:, 1, 0], b[:, 1, 1], b[:, 2, 2] = c, s, -s, c, 1.0
    a = -b
    a[:, 0, 2] = -s * dx + c * dy
    a[:, 1, 2] = -c * dx - s * dy
    return e, a, b


def errors_se3(xi: np.ndarray, xj: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Return the ``EDGE_SE3:QUAT`` errors, shape ``(M, 6)``."""
    return se3.error_vector(se3.between(z, se3.between(xi, xj)))


def linearize_se3(xi: np.ndarray, xj: np.ndarray, z: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return errors ``(M, 6)`` and Jacobians ``A, B`` ``(M, 6, 6)`` of ``EDGE_SE3:QUAT`` edges.

    With ``E = Z^-1 X_i^-1 X_j = (R_E, t_E)``, canonical quaternion ``(v, w)`` of ``R_E`` and
    ``R_z`` the measurement rotation:

    * ``de_t/d(dt_j) = R_E``, ``de_r/d(dv_j) = w I + [v]x``;
    * ``de_t/d(dt_i) = -R_z^T``, ``de_t/d(dv_i) = 2 ([t_E]x R_z^T + R_z^T [t_z]x)``,
      ``de_r/d(dv_i) = -(w I - [v]x) R_z^T``.
    """
    err_pose = se3.between(z, se3.between(xi, xj))
    q = se3.canonical_quat(err_pose[:, 3:])
    v, w = q[:, :3], q[:, 3:]
    e = np.concatenate([err_pose[:, :3], v], 1)
    r_e = se3.quat_to_matrix(q)
    r_zt = np.swapaxes(se3.quat_to_matrix(z[:, 3:]), 1, 2)
    eye = np.eye(3)
    m = z.shape[0]
    a = np.zeros((m, 6, 6))
    b = np.zeros((m, 6, 6))
    b[:, :3, :3] = r_e
    sv = se3.skew(v)
    b[:, 3:, 3:] = w[:, :, None] * eye + sv
    a[:, :3, :3] = -r_zt
    a[:, :3, 3:] = 2.0 * (se3.skew(err_pose[:, :3]) @ r_zt + r_zt @ se3.skew(z[:, :3]))
    a[:, 3:, 3:] = -(w[:, :, None] * eye - sv) @ r_zt
    return e, a, b


def edge_terms(dim: int, poses: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray,
               z: np.ndarray, jacobians: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return errors and (when asked, else empty) Jacobians of edges given as arrays."""
    kernels = compiled()
    if kernels is not None:
        fn = kernels.se2_edges if dim == 2 else kernels.se3_edges
        return fn(kernel_floats(poses), kernel_indices(edge_i), kernel_indices(edge_j),
                  kernel_floats(z), jacobians)
    xi, xj = poses[edge_i], poses[edge_j]
    if jacobians:
        return (linearize_se2 if dim == 2 else linearize_se3)(xi, xj, z)
    d = 3 if dim == 2 else 6
    return (errors_se2 if dim == 2 else errors_se3)(xi, xj, z), np.zeros((0, d, d)), \
        np.zeros((0, d, d))


def edge_errors(graph: PoseGraph, poses: np.ndarray | None = None) -> np.ndarray:
    """Return the error of every edge at ``poses`` (default: the graph's estimate)."""
    x = graph.poses if poses is None else poses
    return edge_terms(graph.dim, x, graph.edge_i, graph.edge_j, graph.measurements, False)[0]


def linearize(graph: PoseGraph, poses: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return errors and Jacobians ``A, B`` of every edge at ``poses``."""
    x = graph.poses if poses is None else poses
    return edge_terms(graph.dim, x, graph.edge_i, graph.edge_j, graph.measurements, True)


def evaluate(graph: PoseGraph, poses: np.ndarray, jacobians: bool = True
             ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Return the errors at ``poses`` and, when they come at no extra cost, the Jacobians.

    2D: errors only (``None``): the Jacobians are cheaper to recompute with
    :func:`linearize` when another iteration needs them than to build for every candidate.
    3D: errors and ``(A, B)``, which share the relative pose and its rotation matrices, unless
    ``jacobians`` is false (an estimate that is only scored). With the compiled kernels the
    errors alone cost a fraction of the Jacobians, so ``(A, B)`` are left to
    :func:`linearize` in 3D too.
    """
    if graph.dim == 2 or not jacobians or compiled() is not None:
        return edge_errors(graph, poses), None
    errors, a, b = linearize(graph, poses)
    return errors, (a, b)


def weighted_squares(errors: np.ndarray, information: np.ndarray) -> np.ndarray:
    """Return ``e^T Omega e`` per edge, shape ``(M,)``."""
    kernels = compiled()
    if (kernels is not None and errors.ndim == 2
            and information.shape == errors.shape + errors.shape[-1:]):
        return kernels.weighted_squares(kernel_floats(errors), kernel_floats(information))
    return np.einsum("mi,mij,mj->m", errors, information, errors)


def chi2(graph: PoseGraph, poses: np.ndarray | None = None) -> float:
    """Return ``sum e^T Omega e`` over all edges, the number g2o reports as chi2."""
    return float(np.sum(weighted_squares(edge_errors(graph, poses), graph.information)))


def retract(dim: int, poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Apply tangent increments ``(N, d)`` to poses ``(N, p)`` with the graph's convention."""
    kernels = compiled()
    if dim == 3 and kernels is not None and poses.ndim == 2 and delta.shape == (len(poses), 6):
        return kernels.se3_retract(kernel_floats(poses), kernel_floats(delta))
    return se2.retract(poses, delta) if dim == 2 else se3.retract(poses, delta)
