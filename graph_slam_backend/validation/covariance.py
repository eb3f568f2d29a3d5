"""The validator of ROS covariances, before they become information matrices.

:func:`covariance_problem` is the reference (numpy, any size); :func:`covariance_problem_3x3`
is the fast path in plain floats that the back-end runs on every 2D odometry message.  Both
return the same :class:`~graph_slam_backend.validation.reasons.Reason` for every input (a
test runs them side by side over the bad-input catalogue).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "clamp_large_variances",
    "covariance_block",
    "covariance_problem",
    "covariance_problem_3x3",
]

_INDEX_2D_FLAT = np.array([0, 1, 5, 6, 7, 11, 30, 31, 35])  # rows/cols (0, 1, 5) of the 6x6
_SYMMETRY_RTOL = 1e-6
_PSD_RTOL = 1e-9


def covariance_block(cov6: Any, dim: int) -> np.ndarray | None:
    """The used block of a ROS covariance: ``(3, 3)`` (x, y, yaw) in 2D, ``(6, 6)`` in 3D.

    ``None`` for a wrong shape; in 2D a NaN block if any of the 36 entries is not finite.
    """
    try:
        a = np.asarray(cov6, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (36,):
        return None
    if dim == 3:
        return a.reshape(6, 6)
    block = a[_INDEX_2D_FLAT].reshape(3, 3)
    if not math.isfinite(a.sum()):  # also on an unused axis: the message is corrupt
        block = np.full((3, 3), np.nan)
    return block


def clamp_large_variances(cov: np.ndarray, max_variance: float) -> np.ndarray:
    """Lower variances above ``max_variance`` to it, keeping the correlations.

    Done before a covariance is carried across poses (re-anchoring, compounding): a huge
    "unused axis" variance (1e10 on a rotation) would otherwise leak into the other axes
    through the adjoint and leave a numerically singular matrix.  The same clamp is applied
    again when the covariance becomes an information matrix.
    """
    var = cov.diagonal()
    if not (var > max_variance).any():
        return cov
    scale = np.where(var > max_variance, np.sqrt(max_variance / np.maximum(var, 1e-300)), 1.0)
    return cov * scale[:, None] * scale[None, :]


def covariance_problem(block: np.ndarray) -> str | None:
    """Reason a covariance block is unusable as a (possibly singular) covariance, or None."""
    if block.shape == (3, 3):
        return covariance_problem_3x3(block.tolist())
    if not np.isfinite(block).all():
        return "non_finite"
    if not block.any():
        return "all_zero"
    diag = block.diagonal()
    if (diag < 0.0).any():
        return "negative_variance"
    scale = float(diag.max())
    if float(np.abs(block - block.T).max()) > _SYMMETRY_RTOL * scale + 1e-300:
        return "not_symmetric"
    if float(np.linalg.eigvalsh(block)[0]) < -_PSD_RTOL * scale:
        return "not_positive_semidefinite"
    return None


def covariance_problem_3x3(m: list[list[float]]) -> str | None:
    """:func:`covariance_problem` for a 3x3 block in plain floats (the per-message 2D path).

    Positive semi-definiteness is checked on the correlation matrix: every principal minor
    must be non-negative (within a tolerance); an axis with zero variance must have zero
    cross terms.
    """
    flat = m[0] + m[1] + m[2]
    if not all(math.isfinite(v) for v in flat):
        return "non_finite"
    if not any(flat):
        return "all_zero"
    d0, d1, d2 = m[0][0], m[1][1], m[2][2]
    if d0 < 0.0 or d1 < 0.0 or d2 < 0.0:
        return "negative_variance"
    tol = _SYMMETRY_RTOL * max(d0, d1, d2) + 1e-300
    if abs(m[0][1] - m[1][0]) > tol or abs(m[0][2] - m[2][0]) > tol or abs(m[1][2] - m[2][1]) > tol:
        return "not_symmetric"
    s0, s1, s2 = math.sqrt(d0), math.sqrt(d1), math.sqrt(d2)
    r = []
    for a, b, sa, sb in ((m[0][1], m[1][0], s0, s1), (m[0][2], m[2][0], s0, s2),
                         (m[1][2], m[2][1], s1, s2)):
        c = 0.5 * (a + b)
        if sa == 0.0 or sb == 0.0:
            if c != 0.0:
                return "not_positive_semidefinite"
            r.append(0.0)
        else:
            r.append(c / (sa * sb))
    r01, r02, r12 = r
    minors = (1.0 - r01 * r01, 1.0 - r02 * r02, 1.0 - r12 * r12,
              1.0 + 2.0 * r01 * r02 * r12 - r01 * r01 - r02 * r02 - r12 * r12)
    if min(minors) < -_PSD_RTOL:
        return "not_positive_semidefinite"
    return None
