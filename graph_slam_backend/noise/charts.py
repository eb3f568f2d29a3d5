"""Covariance charts: the 2D (x, y, yaw) block and the ROS <-> g2o parameterization (numpy only).

ROS covariance is a row-major 6x6 matrix over ``(x, y, z, rot_x, rot_y, rot_z)`` where the
rotation part is over the rotation vector (axis * angle, rad).

* 2D (SE(2)) edges use the error ``(dx, dy, dtheta)``; ``dtheta`` is the rotation about z in
  radians, i.e. the ROS ``rot_z`` axis itself.  The 2D covariance is therefore simply the ROS
  block at rows/cols ``(0, 1, 5)`` (:func:`extract_2d`, :func:`embed_2d`); no scaling.
* 3D (SE(3)) edges follow g2o ``EDGE_SE3:QUAT``, whose error uses the quaternion vector part
  ≈ half the rotation vector (``q_vec = sin(|r|/2) r/|r| ≈ r/2`` to first order), so
  ``Cov_g2o = J Cov_ros J^T`` with ``J = diag(1, 1, 1, 1/2, 1/2, 1/2)``
  (:func:`ros_to_g2o_covariance`) and ``Cov_ros = J^-1 Cov_g2o J^-1`` for publishing
  (:func:`g2o_to_ros_covariance`).  This is the one place that conversion lives.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from graph_slam_backend.validation.errors import InvalidCovarianceError
from graph_slam_backend.validation.reasons import Reason

__all__ = [
    "DEFAULT_UNUSED_VARIANCE",
    "INDICES_2D",
    "J_DIAG",
    "NAMES_6",
    "Mode",
    "as_square",
    "check_mode",
    "embed_2d",
    "extract_2d",
    "g2o_covariance_to_ros",
    "g2o_to_ros_covariance",
    "ros_to_g2o_covariance",
]

Mode = Literal["2d", "3d"]
FloatArray = NDArray[np.float64]

#: Rows/cols of the ROS 6x6 covariance that form the 2D (x, y, yaw) block.
INDICES_2D: tuple[int, int, int] = (0, 1, 5)
#: Axis names of the ROS 6x6 covariance.
NAMES_6 = ("x", "y", "z", "rot_x", "rot_y", "rot_z")

#: Diagonal of J, the first-order map from ROS rotation-vector perturbations to
#: g2o EDGE_SE3:QUAT error coordinates (quaternion vector part = rotvec / 2).
J_DIAG: FloatArray = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
_J_INV_DIAG: FloatArray = 1.0 / J_DIAG

#: Variance written on the axes a 2D system does not estimate (z, roll, pitch)
#: when a 3x3 covariance is embedded into a ROS 6x6 one.  Large = "unknown /
#: do not fuse", the usual ROS habit for unmeasured axes.  It stays finite so
#: that downstream consumers never see inf.
DEFAULT_UNUSED_VARIANCE: float = 1.0e6


def check_mode(mode: str) -> int:
    """Size of the tangent space of a mode: 3 for ``'2d'``, 6 for ``'3d'``.

    Raises
    ------
    ValueError
        For any other mode.
    """
    if mode == "2d":
        return 3
    if mode == "3d":
        return 6
    raise ValueError(f"mode must be '2d' or '3d', got {mode!r}")


def as_square(cov: ArrayLike, n: int, field: str = "covariance") -> FloatArray:
    """Return ``cov`` as a float64 array of shape ``(..., n, n)``.

    A flat trailing dimension of ``n*n`` (ROS message layout, row-major) is accepted and
    reshaped.

    Raises
    ------
    InvalidCovarianceError
        ``bad_shape`` for any other shape.
    """
    a = np.asarray(cov, dtype=np.float64)
    if a.shape[-1:] == (n * n,):
        return a.reshape(a.shape[:-1] + (n, n))
    if a.shape[-2:] != (n, n):
        raise InvalidCovarianceError(
            Reason.BAD_SHAPE,
            f"{field}: expected shape (..., {n}, {n}) or (..., {n * n}), got {a.shape}",
        )
    return a


def extract_2d(cov6: ArrayLike) -> FloatArray:
    """Extract the (x, y, yaw) block, rows/cols ``(0, 1, 5)``.

    Parameters
    ----------
    cov6
        ROS covariance, shape ``(..., 6, 6)`` or flat ``(..., 36)``.

    Returns
    -------
    numpy.ndarray
        Shape ``(..., 3, 3)``, a copy.
    """
    c = as_square(cov6, 6)
    idx = np.asarray(INDICES_2D)
    return c[..., idx[:, None], idx[None, :]].copy()


def embed_2d(cov3: ArrayLike, unused_variance: float = DEFAULT_UNUSED_VARIANCE) -> FloatArray:
    """Embed a (x, y, yaw) covariance into a ROS 6x6 covariance.

    Parameters
    ----------
    cov3
        Shape ``(..., 3, 3)`` (or flat ``(..., 9)``).
    unused_variance
        Variance put on z, rot_x and rot_y (which a 2D system does not
        estimate); their cross terms are zero.  Default
        :data:`DEFAULT_UNUSED_VARIANCE` (large, meaning "unknown").

    Returns
    -------
    numpy.ndarray
        Shape ``(..., 6, 6)``.
    """
    c3 = as_square(cov3, 3)
    out = np.zeros(c3.shape[:-2] + (6, 6))
    out[..., [2, 3, 4], [2, 3, 4]] = float(unused_variance)
    idx = np.asarray(INDICES_2D)
    out[..., idx[:, None], idx[None, :]] = c3
    return out


def ros_to_g2o_covariance(cov6: ArrayLike) -> FloatArray:
    """``Cov_g2o = J Cov_ros J^T`` with ``J = diag(1, 1, 1, 1/2, 1/2, 1/2)``.

    Parameters
    ----------
    cov6
        ROS covariance over (translation, rotation vector), ``(..., 6, 6)``
        or ``(..., 36)``.

    Returns
    -------
    numpy.ndarray
        Covariance over (translation, quaternion vector part), ``(..., 6, 6)``.
    """
    c = as_square(cov6, 6)
    return c * J_DIAG[:, None] * J_DIAG[None, :]


def g2o_to_ros_covariance(cov6: ArrayLike) -> FloatArray:
    """Inverse of :func:`ros_to_g2o_covariance`: ``Cov_ros = J^-1 Cov_g2o J^-T``.

    Parameters
    ----------
    cov6
        Covariance in g2o EDGE_SE3:QUAT parameterization, ``(..., 6, 6)``.

    Returns
    -------
    numpy.ndarray
        ROS covariance, ``(..., 6, 6)``; the rotation block is scaled by 4 and
        the translation/rotation cross terms by 2.
    """
    c = as_square(cov6, 6)
    return c * _J_INV_DIAG[:, None] * _J_INV_DIAG[None, :]


def g2o_covariance_to_ros(
    cov: ArrayLike, mode: Mode, unused_variance: float = DEFAULT_UNUSED_VARIANCE
) -> FloatArray:
    """Convert a back-end (marginal) covariance to a ROS 6x6 covariance.

    Parameters
    ----------
    cov
        ``'2d'``: ``(..., 3, 3)`` over ``(x, y, theta)``; ``'3d'``:
        ``(..., 6, 6)`` in g2o EDGE_SE3:QUAT parameterization.
    mode
        ``'2d'`` or ``'3d'``.
    unused_variance
        2D only: variance of z, rot_x, rot_y (see :func:`embed_2d`).

    Returns
    -------
    numpy.ndarray
        ``(..., 6, 6)`` ROS covariance.
    """
    if check_mode(mode) == 3:
        return embed_2d(cov, unused_variance)
    return g2o_to_ros_covariance(cov)
