"""The validator of ROS covariances, before they become information matrices.

:func:`covariance_problem` is the reference (numpy, any size); :func:`covariance_problem_3x3`
is the fast path in plain floats that the back-end runs on every 2D odometry message.  Both
return the same :class:`~graph_slam_backend.validation.reasons.Reason` for every input (a
test runs them side by side over a catalogue of bad and borderline covariances), checking in
this order:

1. ``non_finite``: an entry is NaN or infinite;
2. ``all_zero``: every entry is zero (ROS habit for "covariance unknown");
3. ``negative_variance``: a diagonal entry is negative;
4. ``not_symmetric``: ``|C_ij - C_ji| > symmetry_rtol * sqrt(C_ii C_jj)`` (plus a tiny
   absolute floor), i.e. an asymmetry above ``symmetry_rtol`` in correlation units; smaller
   asymmetry is averaged away;
5. ``not_positive_semidefinite``: an axis with zero variance has a non-zero cross term, or a
   principal minor of the correlation matrix (over the axes with non-zero variance) is below
   ``-PSD_TOLERANCE`` (Sylvester's criterion for semi-definiteness, scale free).

Singular (semi-definite) covariances pass: the odometry path accepts them, and
:func:`~graph_slam_backend.noise.information.covariance_to_information`, which uses this
validator for its input checks, refuses the ones it cannot invert as ``singular``.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import numpy as np

from graph_slam_backend.validation.reasons import Reason

__all__ = [
    "CLEARLY_DEFINITE_PIVOT",
    "INDEX_2D_FLAT",
    "PSD_TOLERANCE",
    "SYMMETRY_FLOOR",
    "SYMMETRY_RTOL",
    "asymmetric_pairs",
    "clamp_large_variances",
    "correlation_matrix",
    "covariance_block",
    "covariance_problem",
    "covariance_problem_3x3",
    "is_clearly_definite_3x3",
    "is_clearly_definite_6x6",
    "correlation_is_semidefinite",
    "min_principal_minor",
    "zero_variance_cross_terms",
]

#: Flat indices of rows/cols (0, 1, 5) of a row-major 6x6: the 2D block.
INDEX_2D_FLAT = np.array([0, 1, 5, 6, 7, 11, 30, 31, 35])
#: Default relative tolerance of the symmetry check (in correlation units).
SYMMETRY_RTOL = 1e-6
#: How negative a principal minor of the correlation matrix may be (rounding).
PSD_TOLERANCE = 1e-9
#: Absolute floor of the symmetry tolerance.
SYMMETRY_FLOOR = 1e-300
#: Squared Cholesky pivots above this prove a correlation matrix definite (no rounding
#: doubt): the fast exit of :func:`correlation_is_semidefinite`.
CLEARLY_DEFINITE_PIVOT = 1e-8


def covariance_block(cov6: Any, dim: int) -> np.ndarray | None:
    """Return the used block of a ROS covariance: ``(3, 3)`` (x, y, yaw) in 2D, else ``(6, 6)``.

    Parameters
    ----------
    cov6
        36 numbers, row-major (any array-like shape with 36 entries).
    dim
        2 or 3.

    Returns
    -------
    numpy.ndarray | None
        ``None`` for a wrong shape; in 2D a NaN block if any of the 36 entries is not
        finite (also on an unused axis: the message is corrupt).
    """
    try:
        a = np.asarray(cov6, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (36,):
        return None
    if dim == 3:
        return a.reshape(6, 6)
    block = a[INDEX_2D_FLAT].reshape(3, 3)
    if not np.isfinite(a).all():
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


# --------------------------------------------------------------------------- #
# Building blocks of the reference (also used to name the offending elements)
# --------------------------------------------------------------------------- #
def _symmetric_part(block: np.ndarray) -> np.ndarray:
    return 0.5 * (block + block.T)


def asymmetric_pairs(block: np.ndarray, symmetry_rtol: float = SYMMETRY_RTOL) -> np.ndarray:
    """Mask of the entries with ``|C_ij - C_ji| > symmetry_rtol * sqrt(|C_ii C_jj|) + floor``."""
    std = np.sqrt(np.abs(block.diagonal()))
    return np.abs(block - block.T) > symmetry_rtol * (std[:, None] * std) + SYMMETRY_FLOOR


def zero_variance_cross_terms(block: np.ndarray) -> np.ndarray:
    """Mask of the off-diagonal entries (symmetrized) that are non-zero on a zero-variance axis."""
    zero = block.diagonal() == 0.0
    mask = (_symmetric_part(block) != 0.0) & (zero[:, None] | zero[None, :])
    np.fill_diagonal(mask, False)
    return mask


def correlation_matrix(block: np.ndarray) -> np.ndarray:
    """Correlation matrix of the symmetric part; identity rows/cols on zero-variance axes.

    Expects non-negative variances and no cross term on a zero-variance axis.
    """
    var = block.diagonal()
    std = np.sqrt(np.where(var > 0.0, var, 1.0))
    with np.errstate(over="ignore"):  # |C_ij| >> sqrt(C_ii C_jj): infinite, not semi-definite
        corr = _symmetric_part(block) / std[:, None] / std[None, :]
    np.fill_diagonal(corr, 1.0)
    return corr


@functools.lru_cache(maxsize=8)
def _principal_masks(n: int) -> np.ndarray:
    """``(m, n, n)`` masks of the principal submatrices of size ``k >= 2``.

    Outside its submatrix a masked matrix is the identity, which leaves the determinant
    (the principal minor) unchanged, so all minors come from one batched ``det``.
    """
    subsets = [s for k in range(2, n + 1) for s in itertools.combinations(range(n), k)]
    inside = np.zeros((len(subsets), n), dtype=bool)
    for row, subset in enumerate(subsets):
        inside[row, list(subset)] = True
    return inside[:, :, None] & inside[:, None, :]


def min_principal_minor(corr: np.ndarray) -> float:
    """Smallest principal minor of a correlation matrix (1 for the 1x1 minors).

    Sylvester's criterion: a symmetric matrix is positive semi-definite if and only if all
    its principal minors are non-negative.  There are ``2^n - 1`` of them (63 for 6x6).
    ``-inf`` if an entry is infinite or a minor overflows (correlations far above 1).
    """
    if not np.isfinite(corr).all():
        return -math.inf
    n = corr.shape[0]
    if n < 2:
        return 1.0
    with np.errstate(over="ignore", invalid="ignore"):
        minors = np.linalg.det(np.where(_principal_masks(n), corr, np.eye(n)))
    if np.isnan(minors).any():
        return -math.inf
    return min(1.0, float(minors.min()))


def correlation_is_semidefinite(corr: np.ndarray) -> bool:
    """Whether every principal minor of ``corr`` is at least ``-PSD_TOLERANCE``.

    Fast exit first: a Cholesky factorisation that succeeds with pivots far above rounding
    proves the matrix positive definite (every minor positive) without computing the minors.
    """
    try:
        pivots = np.diagonal(np.linalg.cholesky(corr)) ** 2
        if pivots.min() >= CLEARLY_DEFINITE_PIVOT:
            return True
    except np.linalg.LinAlgError:
        pass
    return min_principal_minor(corr) >= -PSD_TOLERANCE


# --------------------------------------------------------------------------- #
# The validator: reference and fast path
# --------------------------------------------------------------------------- #
def covariance_problem(
    block: np.ndarray, *, symmetry_rtol: float = SYMMETRY_RTOL
) -> Reason | None:
    """Reason a square covariance block is unusable as a (possibly singular) covariance.

    The reference implementation (numpy, any size); see the module docstring for the
    checks.  ``None`` if the block is usable.
    """
    if not np.isfinite(block).all():
        return Reason.NON_FINITE
    if not block.any():
        return Reason.ALL_ZERO
    if (block.diagonal() < 0.0).any():
        return Reason.NEGATIVE_VARIANCE
    if asymmetric_pairs(block, symmetry_rtol).any():
        return Reason.NOT_SYMMETRIC
    if not block.diagonal().all() and zero_variance_cross_terms(block).any():
        return Reason.NOT_POSITIVE_SEMIDEFINITE
    if not correlation_is_semidefinite(correlation_matrix(block)):
        return Reason.NOT_POSITIVE_SEMIDEFINITE
    return None


def covariance_problem_3x3(
    m: list[list[float]], *, symmetry_rtol: float = SYMMETRY_RTOL
) -> Reason | None:
    """:func:`covariance_problem` for a 3x3 block in plain floats (the per-message 2D path).

    The same checks, unrolled: the principal minors of the 3x3 correlation matrix are
    ``1 - r_ij^2`` and its determinant.
    """
    flat = m[0] + m[1] + m[2]
    if not all(math.isfinite(v) for v in flat):
        return Reason.NON_FINITE
    if not any(flat):
        return Reason.ALL_ZERO
    d0, d1, d2 = m[0][0], m[1][1], m[2][2]
    if d0 < 0.0 or d1 < 0.0 or d2 < 0.0:
        return Reason.NEGATIVE_VARIANCE
    s0, s1, s2 = math.sqrt(d0), math.sqrt(d1), math.sqrt(d2)
    pairs = ((m[0][1], m[1][0], s0, s1), (m[0][2], m[2][0], s0, s2),
             (m[1][2], m[2][1], s1, s2))
    if any(abs(a - b) > symmetry_rtol * (sa * sb) + SYMMETRY_FLOOR for a, b, sa, sb in pairs):
        return Reason.NOT_SYMMETRIC
    r = []
    for a, b, sa, sb in pairs:
        c = 0.5 * (a + b)
        if sa == 0.0 or sb == 0.0:
            if c != 0.0:
                return Reason.NOT_POSITIVE_SEMIDEFINITE
            r.append(0.0)
        else:
            r.append(c / sa / sb)
    r01, r02, r12 = r
    minors = (1.0 - r01 * r01, 1.0 - r02 * r02, 1.0 - r12 * r12,
              1.0 + 2.0 * r01 * r02 * r12 - r01 * r01 - r02 * r02 - r12 * r12)
    if min(minors) < -PSD_TOLERANCE:
        return Reason.NOT_POSITIVE_SEMIDEFINITE
    return None


def is_clearly_definite_3x3(m: list[list[float]]) -> bool:
    """Whether a 3x3 block is valid (:func:`covariance_problem_3x3`) and far from singular.

    Far: every variance positive and the squared Cholesky pivots of its correlation matrix,
    in plain floats, at least ``1e-8`` (rounding is ~1e-16), so that the conversion to
    information (which refuses pivots below 1e-10 as ``singular``) surely succeeds.
    """
    if covariance_problem_3x3(m) is not None:
        return False
    d0, d1, d2 = m[0][0], m[1][1], m[2][2]
    if d0 <= 0.0 or d1 <= 0.0 or d2 <= 0.0:
        return False
    s0, s1, s2 = math.sqrt(d0), math.sqrt(d1), math.sqrt(d2)
    r01 = 0.5 * (m[0][1] + m[1][0]) / s0 / s1
    r02 = 0.5 * (m[0][2] + m[2][0]) / s0 / s2
    r12 = 0.5 * (m[1][2] + m[2][1]) / s1 / s2
    p1 = 1.0 - r01 * r01
    if not p1 >= CLEARLY_DEFINITE_PIVOT:
        return False
    l21 = (r12 - r01 * r02) / math.sqrt(p1)
    return 1.0 - r02 * r02 - l21 * l21 >= CLEARLY_DEFINITE_PIVOT


def is_clearly_definite_6x6(m: list[list[float]]) -> bool:
    """Whether the reference surely accepts a 6x6 block and converts it to information.

    Exactly the reference's decisions, so never an acceptance the reference would refuse:
    every entry finite and every variance positive (then neither ``all_zero``,
    ``negative_variance`` nor a zero-variance cross term), no pair asymmetric by the very
    formula of :func:`asymmetric_pairs`, and the correlation matrix, built in plain floats
    with the arithmetic of :func:`correlation_matrix` (so bit for bit the reference's),
    factored by the same ``np.linalg.cholesky`` with every squared pivot at least
    ``1e-8``: the fast exit of :func:`correlation_is_semidefinite`, and above the ``1e-10``
    under which the conversion refuses a factor as ``singular`` (the same call on the same
    numbers gives the same factor).  ``False`` means only "not surely": the caller then
    runs the reference.
    """
    flat = [v for row in m for v in row]
    if len(flat) != 36 or not all(math.isfinite(v) for v in flat):
        return False
    var = [m[k][k] for k in range(6)]
    if min(var) <= 0.0:
        return False
    std = [math.sqrt(abs(v)) for v in var]
    corr = [[1.0] * 6 for _ in range(6)]
    for i in range(6):
        for j in range(i + 1, 6):
            a, b = m[i][j], m[j][i]
            if abs(a - b) > SYMMETRY_RTOL * (std[i] * std[j]) + SYMMETRY_FLOOR or \
                    abs(b - a) > SYMMETRY_RTOL * (std[j] * std[i]) + SYMMETRY_FLOOR:
                return False
            corr[i][j] = 0.5 * (a + b) / std[i] / std[j]
            corr[j][i] = 0.5 * (b + a) / std[j] / std[i]
    try:
        pivots = np.diagonal(np.linalg.cholesky(np.array(corr))) ** 2
    except np.linalg.LinAlgError:
        return False
    return bool(pivots.min() >= CLEARLY_DEFINITE_PIVOT)
