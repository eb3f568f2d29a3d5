"""The validator of ROS poses and stamps (plain Python floats: the per-message path).

:func:`check_pose7` is the one pose check: the back-end runs it on every odometry message
and loop closure, :mod:`msg_adapters` on every message it reads.  Rejection details are
:class:`~graph_slam_backend.validation.reasons.Reason` values.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["QUATERNION_NORM_TOLERANCE", "check_pose7", "stamp_reason"]

#: A quaternion whose norm is off 1 by more than this is rejected; nearer ones are normalized.
QUATERNION_NORM_TOLERANCE = 1e-2
_TINY_NORM = float(np.finfo(np.float64).tiny)  # below: zero or denormal quaternion


def check_pose7(
    pose7: Any, max_translation: float = math.inf
) -> tuple[list[float] | None, str, str]:
    """Validate a ROS pose: ``(7 floats, '', '')`` or ``(None, detail, message)``.

    ``detail`` is ``'not_numeric'``, ``'bad_shape'``, ``'non_finite'``,
    ``'translation_too_large'``, ``'zero_quaternion'`` (zero or denormal norm) or
    ``'non_unit_quaternion'`` (norm off 1 by more than 1e-2; near-unit ones are
    normalized later).
    """
    try:
        if isinstance(pose7, np.ndarray) and pose7.dtype == np.float64:
            values = pose7.reshape(-1).tolist()
        else:
            values = [float(v) for v in np.asarray(pose7, dtype=float).reshape(-1)]
    except (TypeError, ValueError):
        return None, "not_numeric", "not a numeric 7-vector"
    if len(values) != 7:
        return None, "bad_shape", f"expected 7 values (x, y, z, qx, qy, qz, qw), got {len(values)}"
    if not all(math.isfinite(v) for v in values):
        return None, "non_finite", f"pose has non-finite values {values}"
    x, y, z, qx, qy, qz, qw = values
    if abs(x) > max_translation or abs(y) > max_translation or abs(z) > max_translation:
        return None, "translation_too_large", (
            f"translation {values[:3]} exceeds max_translation {max_translation} m"
        )
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if norm < _TINY_NORM:
        return None, "zero_quaternion", f"orientation quaternion {values[3:]} is zero or denormal"
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        return None, "non_unit_quaternion", f"orientation quaternion has norm {norm:.6g}, not 1"
    return values, "", ""


def stamp_reason(stamp: int) -> str:
    """Rejection reason of an unset stamp (``<= 0``)."""
    return "zero_stamp" if stamp == 0 else "negative_stamp"
