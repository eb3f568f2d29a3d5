"""Trajectory accuracy: absolute trajectory error (ATE) and relative pose error (RPE).

Poses follow the project conventions: 2D ``(N, 3)`` rows ``(x, y, theta)``, 3D ``(N, 7)`` rows
``(x, y, z, qx, qy, qz, qw)``.  Everything is vectorised over the trajectory.

Alignment
---------
An estimate lives in its own frame (``map`` or ``odom``), the reference in another, so the
ATE is computed after the rigid motion ``T = (R, t)`` (SE(2) in 2D, SE(3) in 3D; no scale
unless asked) that best maps the estimated positions onto the reference positions in the
least-squares sense,

    min_{R, t} sum_k || p_ref_k - (R p_est_k + t) ||^2,

solved in closed form (Horn 1987 / Umeyama 1991): with centred positions and
``H = sum_k (p_ref_k - mu_ref)(p_est_k - mu_est)^T = U D V^T``,
``R = U S V^T``, ``S = diag(1, ..., 1, det(U V^T))`` (a proper rotation even for
reflections/degenerate sets), ``t = mu_ref - R mu_est``; with scale,
``s = trace(D S) / sigma_est^2`` and ``t = mu_ref - s R mu_est``.

Errors
------
* ATE: ``e_k = || p_ref_k - (R p_est_k + t) ||`` (m), reported as RMSE, mean, median, std,
  max; plus the rotation error angle of ``R_ref_k^T (R R_est_k)`` (rad).
* RPE over a step ``delta`` (in samples): ``E_k = (X_ref_k^-1 X_ref_{k+delta})^-1
  (X_est_k^-1 X_est_{k+delta})``; translation error ``||t(E_k)||`` and rotation angle of
  ``E_k``.  Relative motions do not depend on the frame, so RPE needs no alignment.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from graph_slam_backend.geometry import group, se2, se3

__all__ = [
    "Alignment",
    "ErrorStatistics",
    "RelativePoseError",
    "TrajectoryError",
    "absolute_trajectory_error",
    "align_trajectory",
    "apply_alignment",
    "interpolate_reference",
    "relative_pose_error",
    "umeyama_alignment",
]


@dataclass
class Alignment:
    """A similarity ``x -> scale * rotation @ x + translation``.

    Attributes
    ----------
    rotation
        ``(d, d)`` proper rotation (``d`` = 2 or 3).
    translation
        ``(d,)``.
    scale
        1.0 unless the alignment was computed with scale.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float = 1.0

    def as_pose(self) -> np.ndarray:
        """Return the rigid part as a pose.

        ``(x, y, theta)`` in 2D, ``(x, y, z, qx, qy, qz, qw)`` in 3D.
        """
        if self.rotation.shape == (2, 2):
            theta = float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))
            return np.array([*self.translation, theta])
        return np.concatenate([self.translation, se3.matrix_to_quat(self.rotation)])


@dataclass
class ErrorStatistics:
    """Summary statistics of a set of non-negative errors."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStatistics:
        """Statistics of ``errors`` (NaN everywhere for an empty array)."""
        e = np.asarray(errors, dtype=float)
        if e.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, nan, nan, 0)
        return cls(
            rmse=float(np.sqrt(np.mean(e * e))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            count=int(e.size),
        )


@dataclass
class TrajectoryError:
    """Absolute trajectory error after alignment.

    Attributes
    ----------
    translation
        Statistics of the position errors (m).
    rotation
        Statistics of the rotation error angles (rad).
    alignment
        The rigid motion applied to the estimate.
    errors
        ``(N,)`` position errors.
    """

    translation: ErrorStatistics
    rotation: ErrorStatistics
    alignment: Alignment
    errors: np.ndarray

    @property
    def rmse(self) -> float:
        """Translational RMSE (m): the usual single ATE number."""
        return self.translation.rmse

    def to_dict(self) -> dict:
        """JSON-friendly summary (no per-pose arrays)."""
        return {
            "rmse_m": self.translation.rmse,
            "translation_m": asdict(self.translation),
            "rotation_rad": asdict(self.rotation),
            "alignment": {
                "rotation": self.alignment.rotation.tolist(),
                "translation": self.alignment.translation.tolist(),
                "scale": self.alignment.scale,
            },
        }


@dataclass
class RelativePoseError:
    """Relative pose error over pose pairs ``delta`` samples apart."""

    delta: int
    translation: ErrorStatistics
    rotation: ErrorStatistics

    def to_dict(self) -> dict:
        """JSON-friendly summary."""
        return {
            "delta": self.delta,
            "translation_m": asdict(self.translation),
            "rotation_rad": asdict(self.rotation),
        }


# ------------------------------------------------------------------------------ helpers
def _split(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Positions ``(N, d)``, rotation matrices ``(N, d, d)`` and ``d`` of a trajectory."""
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] not in (3, 7):
        raise ValueError(f"expected poses (N, 3) or (N, 7), got shape {poses.shape}")
    if poses.shape[1] == 3:
        return poses[:, :2], se2.rotation_matrix(poses[:, 2]), 2
    return poses[:, :3], se3.quat_to_matrix(se3.normalize_quat(poses[:, 3:])), 3


def _check_pair(estimate: np.ndarray, reference: np.ndarray) -> None:
    if np.shape(estimate) != np.shape(reference):
        raise ValueError(
            f"estimate and reference must have the same shape, got {np.shape(estimate)} and "
            f"{np.shape(reference)}"
        )


def _rotation_angle(rot: np.ndarray) -> np.ndarray:
    """Angles (rad, in [0, pi]) of rotation matrices ``(N, d, d)``."""
    if rot.shape[-1] == 2:
        return np.abs(np.arctan2(rot[..., 1, 0], rot[..., 0, 0]))
    trace = np.trace(rot, axis1=-2, axis2=-1)
    # Robust angle: atan2(|axis-vector part|, cos part).
    vee = np.stack(
        [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
         rot[..., 1, 0] - rot[..., 0, 1]], axis=-1,
    )
    return np.arctan2(0.5 * np.linalg.norm(vee, axis=-1), 0.5 * (trace - 1.0))


# ------------------------------------------------------------------------------ alignment
def umeyama_alignment(
    source: np.ndarray, target: np.ndarray, with_scale: bool = False
) -> Alignment:
    """Least-squares similarity (rigid if ``with_scale`` is False) mapping source to target.

    Parameters
    ----------
    source, target
        ``(N, d)`` corresponding points, ``d`` = 2 or 3.
    with_scale
        Also estimate a scale factor (Umeyama's similarity).

    Returns
    -------
    Alignment
        Minimizes ``sum || target_k - (s R source_k + t) ||^2``.  With fewer than two
        points (or all points equal) the rotation is the identity.
    """
    x = np.asarray(source, dtype=float)
    y = np.asarray(target, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"expected two (N, 2|3) arrays of equal shape, got {x.shape}, {y.shape}")
    d = x.shape[1]
    if x.shape[0] == 0:
        raise ValueError("cannot align empty trajectories")
    mu_x, mu_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mu_x, y - mu_y
    h = yc.T @ xc / x.shape[0]
    if x.shape[0] < 2 or not np.any(h):
        rot, scale = np.eye(d), 1.0
    else:
        u, sv, vt = np.linalg.svd(h)
        s = np.ones(d)
        s[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
        rot = (u * s) @ vt
        scale = 1.0
        if with_scale:
            var_x = float(np.mean(np.sum(xc * xc, axis=1)))
            scale = float(np.sum(sv * s) / var_x) if var_x > 0 else 1.0
    return Alignment(rot, mu_y - scale * rot @ mu_x, scale)


def apply_alignment(poses: np.ndarray, alignment: Alignment) -> np.ndarray:
    """``T * X_k`` for every pose (the scale multiplies positions only)."""
    positions, _, d = _split(poses)
    out = np.array(poses, dtype=float, copy=True)
    out[:, :d] = alignment.scale * positions @ alignment.rotation.T + alignment.translation
    if d == 2:
        phi = np.arctan2(alignment.rotation[1, 0], alignment.rotation[0, 0])
        out[:, 2] = se2.wrap_angle(out[:, 2] + phi)
    else:
        q = se3.matrix_to_quat(alignment.rotation)
        out[:, 3:] = se3.quat_multiply(np.broadcast_to(q, out[:, 3:].shape),
                                       se3.normalize_quat(out[:, 3:]))
    return out


def align_trajectory(
    estimate: np.ndarray, reference: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, Alignment]:
    """Move the estimate onto the reference by the least-squares rigid motion.

    Returns
    -------
    aligned : numpy.ndarray
        Same shape as ``estimate``.
    alignment : Alignment
    """
    _check_pair(estimate, reference)
    p_est, _, _ = _split(estimate)
    p_ref, _, _ = _split(reference)
    alignment = umeyama_alignment(p_est, p_ref, with_scale)
    return apply_alignment(estimate, alignment), alignment


# ------------------------------------------------------------------------------ errors
def absolute_trajectory_error(
    estimate: np.ndarray,
    reference: np.ndarray,
    align: bool = True,
    with_scale: bool = False,
) -> TrajectoryError:
    """ATE of ``estimate`` against ``reference`` (same length, corresponding poses).

    Parameters
    ----------
    estimate, reference
        ``(N, 3)`` or ``(N, 7)`` poses; row ``k`` of both is the same instant.
    align
        Align first (SE(2)/SE(3), see the module docstring); ``False`` compares as given.
    with_scale
        Allow a scale in the alignment (monocular-style evaluation).
    """
    _check_pair(estimate, reference)
    if align:
        aligned, alignment = align_trajectory(estimate, reference, with_scale)
    else:
        _, _, d = _split(estimate)
        aligned, alignment = np.asarray(estimate, dtype=float), Alignment(np.eye(d), np.zeros(d))
    p_est, r_est, _ = _split(aligned)
    p_ref, r_ref, _ = _split(reference)
    errors = np.linalg.norm(p_ref - p_est, axis=1)
    angles = _rotation_angle(np.swapaxes(r_ref, -1, -2) @ r_est)
    return TrajectoryError(ErrorStatistics.of(errors), ErrorStatistics.of(angles), alignment,
                           errors)


def relative_pose_error(
    estimate: np.ndarray, reference: np.ndarray, delta: int = 1
) -> RelativePoseError:
    """RPE over pose pairs ``(k, k + delta)`` (see the module docstring).

    Parameters
    ----------
    estimate, reference
        ``(N, 3)`` or ``(N, 7)`` corresponding poses.
    delta
        Step in samples (>= 1).
    """
    _check_pair(estimate, reference)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    est = np.asarray(estimate, dtype=float)
    ref = np.asarray(reference, dtype=float)
    if est.shape[0] <= delta:
        empty = ErrorStatistics.of(np.empty(0))
        return RelativePoseError(delta, empty, empty)
    lie = se2 if est.shape[1] == 3 else se3
    d_est = lie.between(est[:-delta], est[delta:])
    d_ref = lie.between(ref[:-delta], ref[delta:])
    err = lie.between(d_ref, d_est)
    p, r, _ = _split(err)
    return RelativePoseError(
        delta,
        ErrorStatistics.of(np.linalg.norm(p, axis=1)),
        ErrorStatistics.of(_rotation_angle(r)),
    )


def interpolate_reference(
    query_stamps: np.ndarray, stamps: np.ndarray, poses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate the reference poses at ``query_stamps`` between the bracketing samples.

    Interpolation as :mod:`graph_slam_backend.backend.odometry_history` (linear translation,
    shortest-way yaw / slerp; exact at sample stamps).

    Parameters
    ----------
    query_stamps
        ``(M,)`` integer stamps (ns).
    stamps
        ``(N,)`` increasing integer stamps of the reference.
    poses
        ``(N, 3|7)`` reference poses.

    Returns
    -------
    mask : numpy.ndarray
        ``(M,)`` bool, the queries inside ``[stamps[0], stamps[-1]]``.
    poses : numpy.ndarray
        ``(mask.sum(), 3|7)`` interpolated poses of those queries.
    """
    q = np.asarray(query_stamps, dtype=np.int64)
    t = np.asarray(stamps, dtype=np.int64)
    ref = np.asarray(poses, dtype=float)
    if t.size == 0:
        return np.zeros(q.shape, dtype=bool), ref[:0]
    if np.any(np.diff(t) <= 0):
        order = np.argsort(t, kind="stable")
        t, ref = t[order], ref[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        t, ref = t[keep], ref[keep]
    mask = (q >= t[0]) & (q <= t[-1])
    qq = q[mask]
    hi = np.clip(np.searchsorted(t, qq, side="left"), 0, t.size - 1)
    exact = t[hi] == qq
    lo = np.where(exact, hi, np.maximum(hi - 1, 0))
    span = np.where(exact, 1, t[hi] - t[lo]).astype(float)
    s = np.where(exact, 0.0, (qq - t[lo]).astype(float) / span)
    dim = 2 if ref.shape[1] == 3 else 3
    return mask, group(dim).interpolate(ref[lo], ref[hi], s)
