"""Vectorised checks of many odometry messages at once: which are clearly on the common path.

The batched odometry intake (:mod:`graph_slam_backend.backend.odometry.run_intake`) validates a run
of consecutive messages with these functions and sends every message they do not clear to
the per-message path, which runs the reference validators
(:func:`~graph_slam_backend.validation.pose.check_pose7`,
:func:`~graph_slam_backend.validation.covariance.covariance_problem` and its 3x3 fast path)
and so decides, counts and logs exactly as for a single message.  A row is *cleared* only
when the reference would surely accept it unchanged:

* a pose: finite, every translation component within ``max_translation`` (the reference's
  own comparisons), and a quaternion norm within ``quaternion_tolerance`` of 1 by a margin
  (the reference computes the norm with ``math.hypot``, which may differ from numpy's in the
  last bit);
* a covariance block: finite (all 36 entries), not all zero, every variance positive and at
  most ``max_variance`` (no clamp), symmetric within the reference's tolerance (the same
  formula, element by element), and positive definite as the reference's fast exit
  decides it (Cholesky pivots of the correlation matrix above
  :data:`~graph_slam_backend.validation.covariance.PSD_TOLERANCE`'s rounding doubt; the
  same LAPACK routine per matrix, so the same pivots).

Anything else (a rejection, a clamp, a borderline value) is simply not cleared.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from graph_slam_backend.validation.covariance import (
    CLEARLY_DEFINITE_PIVOT,
    INDEX_2D_FLAT,
    SYMMETRY_FLOOR,
    SYMMETRY_RTOL,
)
from graph_slam_backend.validation.pose import QUATERNION_NORM_TOLERANCE

__all__ = [
    "blocks_of",
    "cleared_factors",
    "correlation_matrices",
    "covariances_cleared",
    "definite_by_cholesky",
    "poses_cleared",
    "symmetric_parts",
]

_NORM_MARGIN = 1e-12  # numpy's quaternion norm vs math.hypot: far below this

BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]


def poses_cleared(
    poses7: FloatArray,
    max_translation: float = math.inf,
    quaternion_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> BoolArray:
    """Rows of ``(N, 7)`` poses that :func:`~.pose.check_pose7` surely accepts."""
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(poses7).all(axis=1)
        inside = (np.abs(poses7[:, :3]) <= max_translation).all(axis=1)
        q = poses7[:, 3:]
        norm = np.sqrt((q * q).sum(axis=1))
        unit = np.abs(norm - 1.0) <= quaternion_tolerance - _NORM_MARGIN
    return finite & inside & unit


def blocks_of(cov36: FloatArray, dim: int) -> FloatArray:
    """Return the used blocks of ``(N, 36)`` ROS covariances (``(N, 3, 3)`` in 2D)."""
    if dim == 2:
        return cov36[:, INDEX_2D_FLAT].reshape(-1, 3, 3)
    return cov36.reshape(-1, 6, 6)


def symmetric_parts(blocks: FloatArray) -> FloatArray:
    """``(C + C^T) / 2`` of a batch of square matrices."""
    return 0.5 * (blocks + np.swapaxes(blocks, -1, -2))


def correlation_matrices(blocks: FloatArray) -> FloatArray:
    """:func:`~.covariance.correlation_matrix` of each matrix of a batch (the same arithmetic)."""
    var = np.diagonal(blocks, axis1=-2, axis2=-1)
    std = np.sqrt(np.where(var > 0.0, var, 1.0))
    with np.errstate(over="ignore"):
        corr = symmetric_parts(blocks) / std[..., :, None] / std[..., None, :]
    n = blocks.shape[-1]
    corr[..., np.arange(n), np.arange(n)] = 1.0
    return corr


def definite_by_cholesky(corr: FloatArray) -> tuple[BoolArray, FloatArray | None]:
    """Which correlation matrices the reference's fast exit proves definite, and their factors.

    Returns
    -------
    definite : numpy.ndarray
        ``(N,)``: the Cholesky factorization succeeded with every squared pivot at least
        :data:`~graph_slam_backend.validation.covariance.CLEARLY_DEFINITE_PIVOT`.
    factors : numpy.ndarray or None
        The lower factors, ``None`` when one matrix of the batch failed (then no row is
        cleared: the caller takes the per-message path).
    """
    try:
        chol = np.linalg.cholesky(corr)
    except np.linalg.LinAlgError:
        return np.zeros(corr.shape[0], dtype=bool), None
    pivots = np.diagonal(chol, axis1=-2, axis2=-1) ** 2
    return pivots.min(axis=1) >= CLEARLY_DEFINITE_PIVOT, chol


def _symmetric(blocks: FloatArray, symmetry_rtol: float) -> BoolArray:
    """Rows with no pair ``|C_ij - C_ji| > rtol * sqrt(C_ii) sqrt(C_jj) + floor``."""
    std = np.sqrt(np.abs(np.diagonal(blocks, axis1=-2, axis2=-1)))
    bound = symmetry_rtol * (std[:, :, None] * std[:, None, :]) + SYMMETRY_FLOOR
    return ~(np.abs(blocks - np.swapaxes(blocks, -1, -2)) > bound).any(axis=(1, 2))


def cleared_factors(
    blocks: FloatArray, max_variance: float, symmetry_rtol: float = SYMMETRY_RTOL,
    candidates: BoolArray | None = None,
) -> tuple[BoolArray, FloatArray]:
    """Blocks the reference accepts unchanged, and the Cholesky factors of their correlations.

    Parameters
    ----------
    blocks
        ``(N, d, d)`` covariance blocks.
    max_variance
        A variance above it would be clamped: not cleared (``inf``: no bound).
    symmetry_rtol
        The reference's symmetry tolerance.
    candidates
        Rows to consider at all (default: every row).

    Returns
    -------
    cleared : numpy.ndarray
        ``(N,)`` bool.
    factors : numpy.ndarray
        ``(M, d, d)``: the lower Cholesky factors of the correlation matrices of the
        ``M`` cleared rows, in order.
    """
    with np.errstate(invalid="ignore", over="ignore"):
        var = np.diagonal(blocks, axis1=-2, axis2=-1)
        ok = np.isfinite(blocks).all(axis=(1, 2)) & (var > 0.0).all(axis=1)
        ok &= (var <= max_variance).all(axis=1)
        ok &= _symmetric(blocks, symmetry_rtol)
    if candidates is not None:
        ok &= candidates
    rows = np.flatnonzero(ok)
    n = blocks.shape[-1]
    if not rows.size:
        return ok, np.zeros((0, n, n))
    definite, chol = definite_by_cholesky(correlation_matrices(blocks[rows]))
    if chol is None:
        return np.zeros_like(ok), np.zeros((0, n, n))
    ok[rows] = definite
    return ok, chol[definite]


def covariances_cleared(
    cov36: FloatArray, blocks: FloatArray, max_variance: float,
    symmetry_rtol: float = SYMMETRY_RTOL,
) -> BoolArray:
    """Rows of ``(N, 36)`` covariances the reference accepts unchanged (no clamp).

    Parameters
    ----------
    cov36
        The whole ROS covariances (every entry must be finite, also on unused 2D axes).
    blocks
        Their used blocks (:func:`blocks_of`).
    max_variance
        A variance above it would be clamped: not cleared.
    symmetry_rtol
        The reference's symmetry tolerance.
    """
    finite = np.isfinite(cov36).all(axis=1)
    return cleared_factors(blocks, max_variance, symmetry_rtol, finite)[0]
