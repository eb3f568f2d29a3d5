"""Chordal initialization: rotations first by linear least squares, then translations.

For every edge ``R_j = R_i R_z``. Relaxing the rotations to free matrices makes this linear
(the chordal relaxation); each solution is projected back to a rotation, and the translations
then follow from the now linear translation errors. Both stages reuse the sparse assembly of
:mod:`graph_slam_backend.linear_system` (with ``A``, ``B`` of the linear residual), so they are
two sparse solves. This is the known cure for initial guesses from which plain Gauss-Newton
diverges (torus, cubicle, sphere with big noise).
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend import se2, se3
from graph_slam_backend.graph import PoseGraph
from graph_slam_backend.linear_solvers import SparseCholesky
from graph_slam_backend.linear_system import build_pattern, edge_blocks, expand_step, fill


def _linear_least_squares(graph: PoseGraph, fixed: np.ndarray, a: np.ndarray, b: np.ndarray,
                          information: np.ndarray, known: list[np.ndarray],
                          solver: SparseCholesky) -> list[np.ndarray]:
    """Minimize ``sum |A u_i + B u_j|^2_Omega`` over the free ``u``, for several right sides.

    ``known`` holds, per right side, ``(N, d)`` values whose fixed rows are the held poses'
    values (free rows are ignored). Returns the completed ``(N, d)`` arrays.
    """
    d = a.shape[-1]
    pattern = build_pattern(graph.edge_i, graph.edge_j, fixed, d)
    solver.analyze(pattern)
    out = []
    for k, u0 in enumerate(known):
        u0 = np.where(fixed[:, None], u0, 0.0)
        e0 = (a @ u0[graph.edge_i][:, :, None] + b @ u0[graph.edge_j][:, :, None])[..., 0]
        h_blocks, g_blocks = edge_blocks(a, b, information, e0)
        h_data, grad = fill(pattern, h_blocks, g_blocks)
        if k == 0:
            solver.factorize(h_data)
        out.append(u0 + expand_step(pattern, solver.solve(-grad), graph.num_poses))
    return out


def _project_rotations(m: np.ndarray) -> np.ndarray:
    """Return the nearest rotation matrices (Frobenius norm) to ``(N, 3, 3)`` matrices."""
    u, _, vt = np.linalg.svd(m)
    det = np.linalg.det(u @ vt)
    u[:, :, 2] *= det[:, None]
    return u @ vt


def chordal_se2(graph: PoseGraph, fixed: np.ndarray, solver: SparseCholesky) -> np.ndarray:
    """Return a chordal initial estimate ``(N, 3)`` of a 2D graph; fixed poses keep theirs."""
    x = graph.poses
    z = graph.measurements
    m = graph.num_edges
    weight = graph.information[:, 2, 2]
    rz = se2.rotation_matrix(z[:, 2])
    eye2 = np.broadcast_to(np.eye(2), (m, 2, 2))
    known = np.stack([np.cos(x[:, 2]), np.sin(x[:, 2])], 1)
    (u,) = _linear_least_squares(graph, fixed, -rz, eye2, weight[:, None, None] * eye2,
                                 [known], solver)
    theta = np.where(fixed, x[:, 2], np.arctan2(u[:, 1], u[:, 0]))
    ri_t = np.swapaxes(se2.rotation_matrix(theta[graph.edge_i]), 1, 2)
    rot = np.swapaxes(rz, 1, 2) @ ri_t
    info_t = graph.information[:, :2, :2]
    t = _translations(graph, fixed, rot, info_t, x[:, :2], solver)
    return np.column_stack([t, theta])


def _translations(graph: PoseGraph, fixed: np.ndarray, rot: np.ndarray, info_t: np.ndarray,
                  known: np.ndarray, solver: SparseCholesky) -> np.ndarray:
    """Solve ``min sum |rot (t_j - t_i) - R_z^T t_z|^2`` for the free translations.

    ``rot`` is ``R_z^T R_i^T`` per edge; the constant ``-R_z^T t_z`` is handled by shifting
    the residual: the linear solve sees ``A u_i + B u_j + c``.
    """
    d = rot.shape[-1]
    z_t = graph.measurements[:, :d]
    rz_t = _measurement_rotation_transposed(graph)
    c = (rz_t @ z_t[:, :, None])[..., 0]
    pattern = build_pattern(graph.edge_i, graph.edge_j, fixed, d)
    solver.analyze(pattern)
    u0 = np.where(fixed[:, None], known, 0.0)
    e0 = (rot @ (u0[graph.edge_j] - u0[graph.edge_i])[:, :, None])[..., 0] - c
    h_blocks, g_blocks = edge_blocks(-rot, rot, info_t, e0)
    h_data, grad = fill(pattern, h_blocks, g_blocks)
    solver.factorize(h_data)
    return u0 + expand_step(pattern, solver.solve(-grad), graph.num_poses)


def _measurement_rotation_transposed(graph: PoseGraph) -> np.ndarray:
    """Return ``R_z^T`` of every edge measurement."""
    z = graph.measurements
    if graph.dim == 2:
        return np.swapaxes(se2.rotation_matrix(z[:, 2]), 1, 2)
    return np.swapaxes(se3.quat_to_matrix(z[:, 3:]), 1, 2)


def chordal_se3(graph: PoseGraph, fixed: np.ndarray, solver: SparseCholesky) -> np.ndarray:
    """Return a chordal initial estimate ``(N, 7)`` of a 3D graph; fixed poses keep theirs."""
    x = graph.poses
    m = graph.num_edges
    rz_t = _measurement_rotation_transposed(graph)
    info = graph.information
    weight = np.trace(info[:, 3:, 3:], axis1=1, axis2=2) / 3.0
    eye3 = np.broadcast_to(np.eye(3), (m, 3, 3))
    r_known = se3.quat_to_matrix(x[:, 3:])
    # Row k of R_j equals row k of R_i times R_z: as columns, r_j = R_z^T r_i.
    rows = _linear_least_squares(graph, fixed, -rz_t, eye3, weight[:, None, None] * eye3,
                                 [r_known[:, k, :] for k in range(3)], solver)
    rotations = _project_rotations(np.stack(rows, 1))
    rotations[fixed] = r_known[fixed]
    rot = rz_t @ np.swapaxes(rotations[graph.edge_i], 1, 2)
    t = _translations(graph, fixed, rot, info[:, :3, :3], x[:, :3], solver)
    quats = se3.matrix_to_quat(rotations)
    quats[fixed] = x[fixed, 3:]
    return np.concatenate([t, quats], 1)


def chordal_initialization(graph: PoseGraph, fixed: np.ndarray,
                           solver: SparseCholesky) -> np.ndarray:
    """Return a chordal initial estimate of the graph's poses (2D or 3D)."""
    if graph.dim == 2:
        return chordal_se2(graph, fixed, solver)
    return chordal_se3(graph, fixed, solver)
