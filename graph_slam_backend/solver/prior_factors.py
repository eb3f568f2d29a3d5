"""Priors on poses: errors and analytic Jacobians, batched over all priors of a kind.

* Full pose (g2o ``EDGE_PRIOR_SE2``, ``EDGE_SE3_PRIOR``): ``e = t2v(Z^-1 X P)`` with ``P``
  the offset (identity in 2D), the pose-pose edges' error with a fixed first pose. 2D
  (component-wise increments): ``e = (R_z^T (t - t_z), wrap(theta - theta_z))``,
  ``J = diag(R_z^T, 1)`` (g2o's ``EdgeSE2Prior``). 3D (right increments): ``X v2t(d) P =
  X P v2t(M d)`` to first order, ``M = [[R_p^T, -2 R_p^T [p]x], [0, R_p^T]]``, so with
  ``E = Z^-1 X P`` and its canonical quaternion ``(v, w)``,
  ``J = [[R_E, 0], [0, w I + [v]x]] M``.
* Position (g2o ``EDGE_PRIOR_SE2_XY``, ``EDGE_SE3_XYZ_PRIOR``): ``e = t - z``;
  ``J = [I, 0]`` in 2D, ``[R, 0]`` in 3D (g2o's ``EdgeSE3XYZPrior``, which reads an offset
  parameter id but does not use it in the error).
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import se2, se3


def pose_prior_terms(dim: int, poses: np.ndarray, pose: np.ndarray, z: np.ndarray,
                     offset: np.ndarray, jacobians: bool = True
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """Return errors ``(K, d)`` and, when asked, Jacobians ``(K, d, d)`` of pose priors."""
    x = poses[pose]
    if dim == 2:
        cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
        dx, dy = x[:, 0] - z[:, 0], x[:, 1] - z[:, 1]
        e = np.stack([cz * dx + sz * dy, -sz * dx + cz * dy,
                      se2.wrap_angle(x[:, 2] - z[:, 2])], 1)
        if not jacobians:
            return e, None
        j = np.zeros((x.shape[0], 3, 3))
        j[:, 0, 0], j[:, 0, 1], j[:, 1, 0], j[:, 1, 1], j[:, 2, 2] = cz, sz, -sz, cz, 1.0
        return e, j
    err_pose = se3.between(z, se3.compose(x, offset))
    q = se3.canonical_quat(err_pose[:, 3:])
    e = np.concatenate([err_pose[:, :3], q[:, :3]], 1)
    if not jacobians:
        return e, None
    k = x.shape[0]
    b = np.zeros((k, 6, 6))
    b[:, :3, :3] = se3.quat_to_matrix(q)
    b[:, 3:, 3:] = q[:, 3:, None] * np.eye(3) + se3.skew(q[:, :3])
    rp_t = np.swapaxes(se3.quat_to_matrix(offset[:, 3:]), 1, 2)
    m = np.zeros((k, 6, 6))
    m[:, :3, :3] = rp_t
    m[:, :3, 3:] = -2.0 * rp_t @ se3.skew(offset[:, :3])
    m[:, 3:, 3:] = rp_t
    return e, b @ m


def position_prior_terms(dim: int, poses: np.ndarray, pose: np.ndarray, z: np.ndarray,
                         jacobians: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Return errors ``(K, dim)`` and, when asked, Jacobians ``(K, dim, d)``."""
    x = poses[pose]
    e = x[:, :dim] - z
    if not jacobians:
        return e, None
    k = x.shape[0]
    if dim == 2:
        j = np.zeros((k, 2, 3))
        j[:, 0, 0] = j[:, 1, 1] = 1.0
        return e, j
    return e, np.concatenate([se3.quat_to_matrix(x[:, 3:]), np.zeros((k, 3, 3))], 2)
