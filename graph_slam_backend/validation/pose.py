"""The validator of ROS poses ``(x, y, z, qx, qy, qz, qw)`` and of stamps.

:func:`check_pose7` is the reference, one pose in plain Python floats: the back-end runs it
on every odometry message and loop closure.  :func:`check_pose7_batch` (built on
:func:`pose7_row_reasons`) is the same check vectorised over ``(..., 7)`` arrays:
:mod:`msg_adapters` runs it on every message and path it reads.  Both give the same
:class:`~graph_slam_backend.validation.reasons.Reason` for every pose (a test runs them side
by side over a catalogue of bad poses), in this order of precedence:

``not_numeric``, ``bad_shape`` (the whole input), then per pose ``non_finite``,
``translation_too_large`` (``|x|``, ``|y|`` or ``|z|`` above ``max_translation``),
``zero_quaternion`` (norm below the smallest normal float: zero or denormal) and
``non_unit_quaternion`` (norm off 1 by more than ``quaternion_tolerance``; nearer ones are
accepted and normalized by the caller).  Norms are computed without overflow or underflow.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from graph_slam_backend.validation.reasons import Reason

__all__ = [
    "QUATERNION_NORM_TOLERANCE",
    "check_pose7",
    "check_pose7_batch",
    "pose7_row_reasons",
    "stamp_reason",
]

FloatArray = NDArray[np.float64]

#: A quaternion whose norm is off 1 by more than this is rejected; nearer ones are normalized.
QUATERNION_NORM_TOLERANCE = 1e-2
_TINY_NORM = float(np.finfo(np.float64).tiny)  # below: zero or denormal quaternion
#: Per-pose reasons in order of precedence; row code ``k > 0`` is ``_ROW_REASONS[k - 1]``.
_ROW_REASONS: tuple[Reason, ...] = (
    Reason.NON_FINITE,
    Reason.TRANSLATION_TOO_LARGE,
    Reason.ZERO_QUATERNION,
    Reason.NON_UNIT_QUATERNION,
)


def _pose_message(
    reason: Reason, values: list[float], norm: float, max_translation: float, tolerance: float
) -> str:
    """Human readable description of a per-pose rejection."""
    if reason is Reason.NON_FINITE:
        return f"has non-finite values {values}"
    if reason is Reason.TRANSLATION_TOO_LARGE:
        return f"translation {values[:3]} exceeds max_translation {max_translation} m"
    if reason is Reason.ZERO_QUATERNION:
        return f"orientation quaternion {values[3:]} is zero or denormal"
    return (
        f"orientation quaternion {values[3:]} has norm {norm!r}, not within {tolerance} of 1"
    )


def check_pose7(
    pose7: Any,
    max_translation: float = math.inf,
    quaternion_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> tuple[list[float] | None, str, str]:
    """Validate one ROS pose: ``(7 floats, '', '')`` or ``(None, detail, message)``.

    Parameters
    ----------
    pose7
        Any 7 numbers (array-like of any shape, flattened).
    max_translation
        Largest accepted absolute value of each translation component, m.
    quaternion_tolerance
        Largest accepted ``| |q| - 1 |``.

    Returns
    -------
    values : list[float] | None
        The 7 values as given (not normalized), or ``None`` if the pose is refused.
    detail : str
        ``''`` or the :class:`Reason` (see the module docstring).
    message : str
        ``''`` or a description of the fault.
    """
    try:
        if type(pose7) is list and all(type(v) is float for v in pose7):
            values = pose7  # the per-message path: plain floats already
        elif isinstance(pose7, np.ndarray) and pose7.dtype == np.float64:
            values = pose7.reshape(-1).tolist()
        else:
            values = [float(v) for v in np.asarray(pose7, dtype=float).reshape(-1)]
    except (TypeError, ValueError):
        return None, Reason.NOT_NUMERIC, "not a numeric 7-vector"
    if len(values) != 7:
        return None, Reason.BAD_SHAPE, (
            f"expected 7 values (x, y, z, qx, qy, qz, qw), got {len(values)}"
        )
    x, y, z, qx, qy, qz, qw = values
    norm = 0.0
    if not all(math.isfinite(v) for v in values):
        reason = Reason.NON_FINITE
    elif abs(x) > max_translation or abs(y) > max_translation or abs(z) > max_translation:
        reason = Reason.TRANSLATION_TOO_LARGE
    else:
        norm = math.hypot(qx, qy, qz, qw)
        if norm < _TINY_NORM:
            reason = Reason.ZERO_QUATERNION
        elif abs(norm - 1.0) > quaternion_tolerance:
            reason = Reason.NON_UNIT_QUATERNION
        else:
            return values, "", ""
    return None, reason, _pose_message(
        reason, values, norm, max_translation, quaternion_tolerance
    )


def _quaternion_norms(q: FloatArray) -> FloatArray:
    """Norms of ``(N, 4)`` quaternions, scaled so that 1e200 and 1e-310 stay exact."""
    amax = np.max(np.abs(q), axis=1)
    safe = np.where((amax > 0.0) & np.isfinite(amax), amax, 1.0)
    return amax * np.sqrt(np.sum((q / safe[:, None]) ** 2, axis=1))


def _row_codes(
    batch: FloatArray, max_translation: float, tolerance: float
) -> tuple[NDArray[np.intp], FloatArray]:
    """Code of every row of ``(N, 7)`` (0: valid, see ``_ROW_REASONS``), quaternion norms."""
    with np.errstate(invalid="ignore", over="ignore"):
        norm = _quaternion_norms(batch[:, 3:])
        conditions = [
            ~np.isfinite(batch).all(axis=1),
            (np.abs(batch[:, :3]) > max_translation).any(axis=1),
            norm < _TINY_NORM,
            np.abs(norm - 1.0) > tolerance,
        ]
    return np.select(conditions, [1, 2, 3, 4], 0), norm


def pose7_row_reasons(
    poses7: FloatArray,
    max_translation: float = math.inf,
    quaternion_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> list[Reason | None]:
    """Return the :class:`Reason` refusing each pose of a float ``(N, 7)`` array (or ``None``).

    Parameters
    ----------
    poses7
        Float array of shape ``(N, 7)``.
    max_translation, quaternion_tolerance
        As in :func:`check_pose7`.

    Returns
    -------
    list[Reason | None]
        One entry per row.
    """
    codes, _ = _row_codes(np.asarray(poses7, dtype=np.float64), max_translation,
                          quaternion_tolerance)
    return [_ROW_REASONS[c - 1] if c else None for c in codes.tolist()]


def check_pose7_batch(
    poses7: Any,
    max_translation: float = math.inf,
    quaternion_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> tuple[FloatArray | None, int | None, str, str]:
    """Validate and normalize poses ``(..., 7)``: :func:`check_pose7` vectorised.

    Parameters
    ----------
    poses7
        A pose ``(7,)`` or a batch with any leading shape, e.g. ``(N, 7)``.
    max_translation, quaternion_tolerance
        As in :func:`check_pose7`.

    Returns
    -------
    poses : numpy.ndarray | None
        A float64 copy of the input with unit quaternions, or ``None`` if a pose is refused.
    index : int | None
        Flat (C order) position of the first refused pose; ``None`` when the input is
        accepted or refused as a whole (``not_numeric``, ``bad_shape``).
    detail : str
        ``''`` or the :class:`Reason`.
    message : str
        ``''`` or a description of the fault.
    """
    try:
        p = np.array(poses7, dtype=np.float64)
    except (TypeError, ValueError):
        return None, None, Reason.NOT_NUMERIC, "not numeric poses"
    if p.shape[-1:] != (7,):
        return None, None, Reason.BAD_SHAPE, (
            f"expected shape (..., 7) (x, y, z, qx, qy, qz, qw), got {p.shape}"
        )
    batch = p.reshape(-1, 7)
    codes, norm = _row_codes(batch, max_translation, quaternion_tolerance)
    bad = np.flatnonzero(codes)
    if bad.size:
        k = int(bad[0])
        reason = _ROW_REASONS[int(codes[k]) - 1]
        message = _pose_message(
            reason, batch[k].tolist(), float(norm[k]), max_translation, quaternion_tolerance
        )
        return None, k, reason, message
    batch[:, 3:] /= norm[:, None]
    return p, None, "", ""


def stamp_reason(stamp: int) -> str:
    """Rejection reason of an unset stamp (``<= 0``): ``zero_stamp`` or ``negative_stamp``."""
    return Reason.ZERO_STAMP if stamp == 0 else Reason.NEGATIVE_STAMP
