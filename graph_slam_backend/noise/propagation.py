"""Moving pose covariances across frames and poses (numpy only).

Perturbation convention
-----------------------
Covariances here are over ROS-ordered tangent vectors, translation first: ``(x, y, yaw)``
in 2D, ``(x, y, z, rot_x, rot_y, rot_z)`` (rotation vector) in 3D.  A *body-frame*
covariance ``C`` of a pose ``T`` describes a right perturbation, ``T_true = T * Exp(eps)``,
``eps ~ N(0, C)``: the frame in which the edge errors ``t2v(Z^-1 X_i^-1 X_j)`` live.  A
ROS message's covariance is along the axes of its header frame (the *parent* frame); its
body-frame form is ``diag(R^T, R^T) C diag(R, R)`` (2D: ``diag(R^T, 1) C diag(R, 1)``).

Across a pose ``T`` a perturbation moves by the adjoint, ``T Exp(eps) = Exp(Ad(T) eps) T``
(``group(dim).adjoint``), so ``Cov' = Ad C Ad^T`` (:func:`propagate_covariance`).
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import group

__all__ = [
    "body_to_parent_covariance",
    "floor_covariance",
    "parent_to_body_covariance",
    "propagate_covariance",
    "stddev_covariance",
]


def propagate_covariance(cov: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Propagate a covariance: ``A C A^T`` for batches of matrices (broadcasting)."""
    return transform @ cov @ np.swapaxes(transform, -1, -2)


def parent_to_body_covariance(cov: np.ndarray, pose: np.ndarray, dim: int) -> np.ndarray:
    """Re-express a pose covariance given along the parent frame's axes in the body frame."""
    rot = group(dim).tangent_rotation(pose)
    return propagate_covariance(cov, np.swapaxes(rot, -1, -2))


def body_to_parent_covariance(cov: np.ndarray, pose: np.ndarray, dim: int) -> np.ndarray:
    """Inverse of :func:`parent_to_body_covariance`."""
    return propagate_covariance(cov, group(dim).tangent_rotation(pose))


def floor_covariance(cov: np.ndarray, floor: float) -> np.ndarray:
    """Symmetrize and raise every eigenvalue of ``cov`` to at least ``floor``."""
    sym = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    values, vectors = np.linalg.eigh(sym)
    values = np.maximum(values, floor)
    return (vectors * values[..., None, :]) @ np.swapaxes(vectors, -1, -2)


_USED_AXES = {2: [0, 1, 5], 3: [0, 1, 2, 3, 4, 5]}  # ROS axes a dimension uses


def stddev_covariance(stddev6: list[float] | np.ndarray, dim: int) -> np.ndarray:
    """Diagonal covariance from ROS-ordered standard deviations (2D keeps x, y, rot_z)."""
    std = np.asarray(stddev6, dtype=float)[_USED_AXES[dim]]
    return np.diag(std**2)
