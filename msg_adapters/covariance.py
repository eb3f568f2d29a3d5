"""Covariance fields: flat row-major ``float64[36]`` <-> ``(6, 6)`` arrays.

Only the layout is handled here.  Validation, clamping and the conversion to
information matrices live in :mod:`graph_slam_backend.noise.information`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["covariance_from_msg", "covariance_to_msg", "covariance_to_msg_array"]


def covariance_from_msg(flat36: Any, field: str = "covariance") -> NDArray[np.float64]:
    """Read a ``float64[36]`` message field (list, tuple or numpy) into ``(6, 6)``.

    Parameters
    ----------
    flat36
        The 36 values, row-major over ``(x, y, z, rot_x, rot_y, rot_z)``.
    field
        Name used in the error message.

    Returns
    -------
    numpy.ndarray
        A float64 ``(6, 6)`` copy (never a view of the message's buffer).

    Raises
    ------
    ValueError
        If there are not exactly 36 values.
    """
    a = np.array(flat36, dtype=np.float64)
    if a.size != 36 or a.ndim != 1:
        raise ValueError(f"{field}: expected 36 values, got shape {a.shape}")
    return a.reshape(6, 6)


def covariance_to_msg_array(cov6: ArrayLike) -> NDArray[np.float64]:
    """``(6, 6)`` (or ``(36,)``) -> contiguous float64 ``(36,)`` array.

    This is the representation both rosbags and rclpy accept for a
    ``float64[36]`` field without per-element conversion.
    """
    a = np.array(cov6, dtype=np.float64)
    if a.size != 36 or a.shape not in ((6, 6), (36,)):
        raise ValueError(f"expected a (6, 6) or (36,) covariance, got shape {a.shape}")
    return np.ascontiguousarray(a.reshape(36))


def covariance_to_msg(cov6: ArrayLike) -> list[float]:
    """``(6, 6)`` -> list of 36 Python floats, row-major."""
    return covariance_to_msg_array(cov6).tolist()
