"""Covariance <-> information conversion for pose-graph edges (numpy only).

This module is the single place where ROS covariances become the information
matrices stored on edges, and where back-end covariances become ROS
covariances again for publishing.

Parameterization convention
---------------------------
ROS covariance is a row-major 6x6 matrix over ``(x, y, z, rot_x, rot_y, rot_z)``
where the rotation part is over the rotation vector (axis * angle, rad).

* 2D (SE(2)) edges use the error ``(dx, dy, dtheta)``; ``dtheta`` is the
  rotation about z in radians, i.e. the ROS ``rot_z`` axis itself.  The 2D
  covariance is therefore simply the ROS block at rows/cols ``(0, 1, 5)``; no
  scaling is involved.
* 3D (SE(3)) edges follow g2o ``EDGE_SE3:QUAT``.  ROS rotation covariance is over
  the rotation vector; g2o EDGE_SE3:QUAT's error uses the quaternion vector part
  ≈ half the rotation vector, so Cov_g2o = J Cov_ros J^T,
  J = diag(1,1,1,½,½,½).  (``q_vec = sin(|r|/2) r/|r| ≈ r/2`` to first order.)
  The information stored on a 3D edge is ``inv(Cov_g2o) = J^-1 inv(Cov_ros) J^-1``,
  so a ROS rotation variance ``s`` becomes an information of ``4 / s``.
  Publishing goes the other way: ``Cov_ros = J^-1 Cov_g2o J^-1``.

Sanitising input covariances
----------------------------
Drivers put 0, 9999 or 1e10 on axes they do not measure, sometimes publish an
all-zero matrix ("unknown", by ROS habit), and occasionally publish garbage.
:func:`covariance_to_information` never inverts blindly:

1. every one of the 36 entries must be finite (``non_finite``);
2. the full matrix must be symmetric up to a relative tolerance; small
   asymmetry is symmetrized away (``not_symmetric``);
3. the block that is used (2D: rows/cols 0, 1, 5; 3D: everything) must not be
   all zero (``all_zero``, so callers can apply their own policy);
4. variances must not be negative (``negative_variance``);
5. diagonal variances are clamped into ``[min_variance, max_variance]`` while
   keeping the correlation structure (``C' = S' R S'`` with ``R`` the
   correlation matrix and ``S'`` the clamped standard deviations), so clamping
   cannot by itself destroy positive definiteness;
6. positive definiteness is verified with a Cholesky factorisation of the
   correlation matrix (scale free), which is then used for the inversion
   (``not_positive_definite``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEFAULT_UNUSED_VARIANCE",
    "INDICES_2D",
    "J_DIAG",
    "CovarianceLimits",
    "InvalidCovarianceError",
    "covariance_to_information",
    "embed_2d",
    "extract_2d",
    "g2o_covariance_to_ros",
    "g2o_to_ros_covariance",
    "information_to_ros_covariance",
    "ros_to_g2o_covariance",
]

Mode = Literal["2d", "3d"]
FloatArray = NDArray[np.float64]

#: Rows/cols of the ROS 6x6 covariance that form the 2D (x, y, yaw) block.
INDICES_2D: tuple[int, int, int] = (0, 1, 5)

#: Diagonal of J, the first-order map from ROS rotation-vector perturbations to
#: g2o EDGE_SE3:QUAT error coordinates (quaternion vector part = rotvec / 2).
J_DIAG: FloatArray = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
_J_INV_DIAG: FloatArray = 1.0 / J_DIAG

#: Variance written on the axes a 2D system does not estimate (z, roll, pitch)
#: when a 3x3 covariance is embedded into a ROS 6x6 one.  Large = "unknown /
#: do not fuse", the usual ROS habit for unmeasured axes.  It stays finite so
#: that downstream consumers never see inf.
DEFAULT_UNUSED_VARIANCE: float = 1.0e6

# Cholesky pivots of the correlation matrix below this (i.e. 1 - R^2 of an axis
# regressed on the previous ones) mean "numerically singular".
_MIN_CORRELATION_PIVOT = 1.0e-10
_NAMES_6 = ("x", "y", "z", "rot_x", "rot_y", "rot_z")


class InvalidCovarianceError(ValueError):
    """A covariance (or information) matrix that cannot be used.

    Parameters
    ----------
    reason
        Machine readable code: ``'non_finite'``, ``'not_symmetric'``,
        ``'all_zero'``, ``'negative_variance'``, ``'not_positive_definite'``
        or ``'bad_shape'``.
    message
        Human readable description naming the field / element.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class CovarianceLimits:
    """Bounds applied to input covariances before inversion.

    Attributes
    ----------
    min_variance
        Smallest accepted variance; smaller ones (including 0) are raised to
        it.  Bounds the information, keeping the normal equations conditioned.
    max_variance
        Largest accepted variance; larger ones (9999, 1e10 on unmeasured
        axes) are lowered to it, giving a small but non-zero information.
    symmetry_rtol
        Relative tolerance of the symmetry check: ``|C_ij - C_ji|`` may not
        exceed ``symmetry_rtol * sqrt(|C_ii C_jj|)`` (plus a tiny absolute
        floor).  Asymmetry within the tolerance is averaged away.
    """

    min_variance: float = 1.0e-9
    max_variance: float = 1.0e6
    symmetry_rtol: float = 1.0e-6

    def __post_init__(self) -> None:
        lo, hi = self.min_variance, self.max_variance
        if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo < hi):
            raise ValueError(
                f"CovarianceLimits needs 0 < min_variance < max_variance < inf, "
                f"got min_variance={lo!r}, max_variance={hi!r}"
            )
        if not (np.isfinite(self.symmetry_rtol) and self.symmetry_rtol >= 0.0):
            raise ValueError(f"symmetry_rtol must be finite and >= 0, got {self.symmetry_rtol!r}")


DEFAULT_LIMITS = CovarianceLimits()


# --------------------------------------------------------------------------- #
# Block extraction / embedding
# --------------------------------------------------------------------------- #
def _as_square(cov: ArrayLike, n: int, field: str = "covariance") -> FloatArray:
    """Return ``cov`` as a float64 array of shape ``(..., n, n)``.

    A flat trailing dimension of ``n*n`` (ROS message layout, row-major) is
    accepted and reshaped.
    """
    a = np.asarray(cov, dtype=np.float64)
    if a.shape[-1:] == (n * n,):
        return a.reshape(a.shape[:-1] + (n, n))
    if a.shape[-2:] != (n, n):
        raise InvalidCovarianceError(
            "bad_shape", f"{field}: expected shape (..., {n}, {n}) or (..., {n * n}), got {a.shape}"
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
    c = _as_square(cov6, 6)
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
    c3 = _as_square(cov3, 3)
    out = np.zeros(c3.shape[:-2] + (6, 6))
    out[..., [2, 3, 4], [2, 3, 4]] = float(unused_variance)
    idx = np.asarray(INDICES_2D)
    out[..., idx[:, None], idx[None, :]] = c3
    return out


# --------------------------------------------------------------------------- #
# ROS <-> g2o parameterization (3D)
# --------------------------------------------------------------------------- #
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
    c = _as_square(cov6, 6)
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
    c = _as_square(cov6, 6)
    return c * _J_INV_DIAG[:, None] * _J_INV_DIAG[None, :]


# --------------------------------------------------------------------------- #
# Validation + inversion
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class _Layout:
    """How rows of a matrix map onto a message field, for error messages.

    ``axes[i]`` is the position of row ``i`` in a flat row-major field of
    ``width * width`` elements; ``names[i]`` the axis name.
    """

    width: int
    axes: tuple[int, ...]
    names: tuple[str, ...]

    def element(self, field: str, i: int, j: int) -> str:
        a, b = self.axes[i], self.axes[j]
        return (
            f"{field}[{a * self.width + b}] (row {a} '{self.names[i]}', col {b} '{self.names[j]}')"
        )


_LAYOUT_6 = _Layout(6, tuple(range(6)), _NAMES_6)
_LAYOUT_2D = _Layout(6, INDICES_2D, tuple(_NAMES_6[k] for k in INDICES_2D))
_LAYOUT_3 = _Layout(3, (0, 1, 2), ("x", "y", "theta"))


def _layout(n: int) -> _Layout:
    if n == 6:
        return _LAYOUT_6
    if n == 3:
        return _LAYOUT_3
    return _Layout(n, tuple(range(n)), tuple(str(k) for k in range(n)))


def _check_finite(c: FloatArray, field: str, layout: _Layout) -> None:
    bad = np.argwhere(~np.isfinite(c))
    if bad.size:
        i, j = (int(v) for v in bad[0])
        raise InvalidCovarianceError(
            "non_finite",
            f"{layout.element(field, i, j)} = {float(c[i, j])!r} is not finite "
            f"({len(bad)} non-finite element(s))",
        )


def _symmetrize(c: FloatArray, rtol: float, field: str, layout: _Layout) -> FloatArray:
    d = np.abs(np.diag(c))
    tol = rtol * np.sqrt(np.outer(d, d)) + 1e-300
    diff = np.abs(c - c.T)
    bad = np.argwhere(diff > tol)
    if bad.size:
        i, j = (int(v) for v in bad[0])
        raise InvalidCovarianceError(
            "not_symmetric",
            f"{field} is not symmetric: {layout.element(field, i, j)} = "
            f"{float(c[i, j])!r} but {layout.element(field, j, i)} = {float(c[j, i])!r}",
        )
    return 0.5 * (c + c.T)


def _sanitize_covariance(
    cov: ArrayLike, limits: CovarianceLimits, field: str, layout: _Layout
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Validate and clamp a symmetric covariance (any size ``n``).

    Performs steps 3-6 of the module docstring (all-zero check, negative
    variance check, correlation-preserving clamping, Cholesky).  Finiteness and
    symmetry must have been checked by the caller (as
    :func:`covariance_to_information` does).

    Parameters
    ----------
    cov
        Shape ``(n, n)``, finite and symmetric.
    limits
        Clamping bounds.
    field, layout
        Used in error messages.

    Returns
    -------
    cov_clamped : numpy.ndarray
        ``S' R S'``, shape ``(n, n)``.
    std : numpy.ndarray
        Clamped standard deviations ``diag(S')``, shape ``(n,)``.
    chol_corr : numpy.ndarray
        Lower Cholesky factor of the correlation matrix ``R``.

    Raises
    ------
    InvalidCovarianceError
        ``all_zero``, ``negative_variance`` or ``not_positive_definite``.
    """
    c = np.asarray(cov, dtype=np.float64)
    if not np.any(c):
        raise InvalidCovarianceError(
            "all_zero",
            f"{field} is all zero (covariance unknown) on axes {', '.join(layout.names)}",
        )
    var = np.diag(c).copy()
    neg = np.flatnonzero(var < 0.0)
    if neg.size:
        k = int(neg[0])
        raise InvalidCovarianceError(
            "negative_variance",
            f"{field}: variance {layout.element(field, k, k)} = {float(var[k])!r} is negative",
        )
    std = np.sqrt(var)
    positive = std > 0.0
    # Correlation matrix; an axis with zero variance must have zero cross terms.
    zero_rows = ~positive
    if np.any(zero_rows):
        offending = np.argwhere((c != 0.0) & (zero_rows[:, None] | zero_rows[None, :]))
        offending = offending[offending[:, 0] != offending[:, 1]]
        if offending.size:
            i, j = (int(v) for v in offending[0])
            raise InvalidCovarianceError(
                "not_positive_definite",
                f"{field} is not positive semi-definite: {layout.element(field, i, j)} = "
                f"{float(c[i, j])!r} is non-zero while a corresponding variance is zero",
            )
    safe = np.where(positive, std, 1.0)
    corr = c / safe[:, None] / safe[None, :]
    np.fill_diagonal(corr, 1.0)
    try:
        chol = np.linalg.cholesky(corr)
    except np.linalg.LinAlgError:
        chol = None
    if chol is None or np.min(np.diag(chol)) ** 2 < _MIN_CORRELATION_PIVOT:
        eig = np.linalg.eigvalsh(c)
        raise InvalidCovarianceError(
            "not_positive_definite",
            f"{field} is not positive definite (Cholesky of its correlation matrix failed or is "
            f"numerically singular; eigenvalues {np.array2string(eig, precision=3)})",
        )
    std_c = np.sqrt(np.clip(var, limits.min_variance, limits.max_variance))
    cov_c = corr * std_c[:, None] * std_c[None, :]
    return cov_c, std_c, chol


def _inverse_from_parts(std: FloatArray, chol_corr: FloatArray, scale: FloatArray) -> FloatArray:
    """``inv(diag(scale) S R S diag(scale))`` from the Cholesky factor of ``R``."""
    n = std.shape[0]
    linv = np.linalg.solve(chol_corr, np.eye(n))  # L^-1, tiny matrices
    rinv = linv.T @ linv
    d = 1.0 / (std * scale)
    info = rinv * d[:, None] * d[None, :]
    return 0.5 * (info + info.T)


def covariance_to_information(
    cov6: ArrayLike,
    mode: Mode,
    limits: CovarianceLimits = DEFAULT_LIMITS,
    field: str = "covariance",
) -> FloatArray:
    """Turn a ROS 6x6 covariance into an edge information matrix.

    Parameters
    ----------
    cov6
        ROS covariance, shape ``(6, 6)`` or flat ``(36,)`` (row-major).
    mode
        ``'2d'``: information over ``(dx, dy, dtheta)``, using rows/cols
        ``(0, 1, 5)`` only (other axes are ignored except for the finiteness
        and symmetry checks).  ``'3d'``: information over g2o EDGE_SE3:QUAT
        error ``(dx, dy, dz, qx, qy, qz)``, i.e. ``inv(J C J^T)``.
    limits
        Variance clamping bounds and symmetry tolerance.
    field
        Name of the message field, used in error messages.

    Returns
    -------
    numpy.ndarray
        Symmetric positive-definite information, ``(3, 3)`` or ``(6, 6)``.

    Raises
    ------
    InvalidCovarianceError
        With ``reason`` in ``'bad_shape'``, ``'non_finite'``,
        ``'not_symmetric'``, ``'all_zero'``, ``'negative_variance'``,
        ``'not_positive_definite'``.
    """
    c = _as_square(cov6, 6, field)
    if c.shape != (6, 6):
        raise InvalidCovarianceError(
            "bad_shape", f"{field}: expected one 6x6 matrix, got {c.shape}"
        )
    _check_finite(c, field, _LAYOUT_6)
    c = _symmetrize(c, limits.symmetry_rtol, field, _LAYOUT_6)
    if mode == "2d":
        idx = np.asarray(INDICES_2D)
        block = c[idx[:, None], idx[None, :]]
        _, std, chol = _sanitize_covariance(block, limits, field, _LAYOUT_2D)
        return _inverse_from_parts(std, chol, np.ones(3))
    if mode == "3d":
        _, std, chol = _sanitize_covariance(c, limits, field, _LAYOUT_6)
        return _inverse_from_parts(std, chol, J_DIAG)
    raise ValueError(f"mode must be '2d' or '3d', got {mode!r}")


# --------------------------------------------------------------------------- #
# Back to ROS (publishing)
# --------------------------------------------------------------------------- #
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
    if mode == "2d":
        return embed_2d(cov, unused_variance)
    if mode == "3d":
        return g2o_to_ros_covariance(cov)
    raise ValueError(f"mode must be '2d' or '3d', got {mode!r}")


def information_to_ros_covariance(
    info: ArrayLike,
    mode: Mode,
    unused_variance: float = DEFAULT_UNUSED_VARIANCE,
    field: str = "information",
) -> FloatArray:
    """Invert an information matrix (g2o parameterization) into a ROS covariance.

    Parameters
    ----------
    info
        ``(3, 3)`` for ``'2d'``, ``(6, 6)`` for ``'3d'``; must be finite,
        symmetric and positive definite (checked with a Cholesky).
    mode
        ``'2d'`` or ``'3d'``.
    unused_variance
        2D only: variance of z, rot_x, rot_y.
    field
        Name used in error messages.

    Returns
    -------
    numpy.ndarray
        ``(6, 6)`` ROS covariance (3D: ``J^-1 inv(info) J^-T``).

    Raises
    ------
    InvalidCovarianceError
        ``'bad_shape'``, ``'non_finite'``, ``'not_symmetric'`` or
        ``'not_positive_definite'`` (e.g. a singular / gauge-free information).
    """
    n = 3 if mode == "2d" else 6
    if mode not in ("2d", "3d"):
        raise ValueError(f"mode must be '2d' or '3d', got {mode!r}")
    a = _as_square(info, n, field)
    if a.shape != (n, n):
        raise InvalidCovarianceError("bad_shape", f"{field}: expected ({n}, {n}), got {a.shape}")
    _check_finite(a, field, _layout(n))
    a = _symmetrize(a, 1e-6, field, _layout(n))
    d = np.sqrt(np.abs(np.diag(a)))
    if np.any(d == 0.0):
        raise InvalidCovarianceError("not_positive_definite", f"{field} has a zero diagonal entry")
    try:
        chol = np.linalg.cholesky(a / d[:, None] / d[None, :])
    except np.linalg.LinAlgError:
        raise InvalidCovarianceError(
            "not_positive_definite", f"{field} is not positive definite, cannot invert"
        ) from None
    if np.min(np.diag(chol)) ** 2 < _MIN_CORRELATION_PIVOT:
        raise InvalidCovarianceError("not_positive_definite", f"{field} is numerically singular")
    cov = _inverse_from_parts(d, chol, np.ones(n))
    return g2o_covariance_to_ros(cov, mode, unused_variance)
