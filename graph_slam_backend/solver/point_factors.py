"""Pose-point observations: errors and analytic Jacobians, batched over all observations.

The error is g2o's for ``EDGE_SE2_XY`` (2D) and ``EDGE_SE3_TRACKXYZ`` (3D): the point in the
sensor frame minus the measurement, ``e = (X P)^-1 l - z`` with ``X = (R, t)`` the pose,
``P = (R_p, p)`` the sensor offset (g2o's ``PARAMS_SE3OFFSET``; identity in 2D) and ``l`` the
point. With ``y = R^T (l - t)`` the point in the body frame:

* 2D (component-wise pose increments, as the pose-pose edges): ``de/dt = -R^T``,
  ``de/dtheta = dR^T/dtheta (l - t)``, ``de/dl = R^T``;
* 3D (right increments ``X v2t(dt, dv)``, ``dv`` the quaternion vector part):
  ``de/ddt = -R_p^T``, ``de/ddv = 2 R_p^T [y]x``, ``de/dl = R_p^T R^T`` (g2o's
  ``EdgeSE3PointXYZ::linearizeOplus``).

Bearing-range (2D, GTSAM's ``BearingRangeFactor<Pose2, Point2>``): with the same ``y``,
``e = (wrap(atan2(y_2, y_1) - b), |y| - r)``; ``d bearing / dy = (-y_2, y_1) / |y|^2``,
``d range / dy = y^T / |y|``, chained with ``dy/dx`` and ``dy/dl`` above. At zero range it
is undefined: the Jacobians are zero there and such a point is reported as undetermined,
never solved.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import se2, se3


def observation_terms(dim: int, poses: np.ndarray, points: np.ndarray, pose: np.ndarray,
                      point: np.ndarray, z: np.ndarray, offset: np.ndarray,
                      jacobians: bool = True
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Return errors ``(K, dim)`` and, when asked, ``de/dx`` ``(K, dim, d)``, ``de/dl``.

    ``pose`` and ``point`` index ``poses`` and ``points`` per observation; ``offset`` is
    ``(K, 7)`` (ignored in 2D).
    """
    x, lm = poses[pose], points[point]
    if dim == 2:
        return _terms_2d(x, lm, z, jacobians)
    return _terms_3d(x, lm, z, offset, jacobians)


def _terms_2d(x: np.ndarray, lm: np.ndarray, z: np.ndarray, jacobians: bool):  # noqa: ANN202
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    dx, dy = lm[:, 0] - x[:, 0], lm[:, 1] - x[:, 1]
    e = np.stack([c * dx + s * dy - z[:, 0], -s * dx + c * dy - z[:, 1]], 1)
    if not jacobians:
        return e, None, None
    k = x.shape[0]
    j_point = np.empty((k, 2, 2))
    j_point[:, 0, 0], j_point[:, 0, 1], j_point[:, 1, 0], j_point[:, 1, 1] = c, s, -s, c
    j_pose = np.empty((k, 2, 3))
    j_pose[:, :, :2] = -j_point
    j_pose[:, 0, 2] = -s * dx + c * dy
    j_pose[:, 1, 2] = -c * dx - s * dy
    return e, j_pose, j_point


def _terms_3d(x: np.ndarray, lm: np.ndarray, z: np.ndarray, offset: np.ndarray,
              jacobians: bool):  # noqa: ANN202
    r_t = np.swapaxes(se3.quat_to_matrix(x[:, 3:]), 1, 2)
    y = (r_t @ (lm - x[:, :3])[:, :, None])[..., 0]
    rp_t = np.swapaxes(se3.quat_to_matrix(offset[:, 3:]), 1, 2)
    e = (rp_t @ (y - offset[:, :3])[:, :, None])[..., 0] - z
    if not jacobians:
        return e, None, None
    j_pose = np.concatenate([-rp_t, 2.0 * rp_t @ se3.skew(y)], 2)
    return e, j_pose, rp_t @ r_t


def observation_estimate(dim: int, poses: np.ndarray, pose: np.ndarray, z: np.ndarray,
                         offset: np.ndarray) -> np.ndarray:
    """Return the point each observation puts in the world: ``X P z`` (g2o's initial guess)."""
    x = poses[pose]
    if dim == 2:
        c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
        return np.stack([x[:, 0] + c * z[:, 0] - s * z[:, 1],
                         x[:, 1] + s * z[:, 0] + c * z[:, 1]], 1)
    sensor = se3.compose(x, offset)
    return sensor[:, :3] + se3.rotate(sensor[:, 3:], z)


def bearing_range_terms(poses: np.ndarray, points: np.ndarray, pose: np.ndarray,
                        point: np.ndarray, z: np.ndarray, jacobians: bool = True
                        ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Return 2D bearing-range errors ``(K, 2)`` and, when asked, ``de/dx``, ``de/dl``."""
    y, j_pose, j_point = _terms_2d(poses[pose], points[point], np.zeros((pose.shape[0], 2)),
                                   jacobians)
    r2 = np.einsum("ki,ki->k", y, y)
    r = np.sqrt(r2)
    e = np.stack([se2.wrap_angle(np.arctan2(y[:, 1], y[:, 0]) - z[:, 0]), r - z[:, 1]], 1)
    if not jacobians:
        return e, None, None
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.stack([np.stack([-y[:, 1] / r2, y[:, 0] / r2], 1), y / r[:, None]], 1)
    d = np.where(np.isfinite(d), d, 0.0)  # zero range: no gradient (the point is reported)
    return e, d @ j_pose, d @ j_point
