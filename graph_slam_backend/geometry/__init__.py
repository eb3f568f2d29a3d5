"""Lie groups SE(2) and SE(3), batch-first (numpy only).

:func:`group` returns the module for a dimension, :mod:`~graph_slam_backend.geometry.se2` or
:mod:`~graph_slam_backend.geometry.se3`, so code above this tier needs no ``if dim == 2
else`` branches.  Both modules offer the same functions on batches of poses: ``identity``,
``compose``, ``inverse``, ``between``, ``retract``, ``adjoint``, ``tangent_rotation``,
``interpolate``, ``from_pose7`` / ``to_pose7`` (the ROS ``(x, y, z, qx, qy, qz, qw)``
conversions, which live nowhere else), ``to_matrix`` / ``from_matrix``, and the constants
``DIM``, ``POSE_SIZE``, ``TANGENT_SIZE``.  Conventions: :mod:`.conventions`.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from graph_slam_backend.geometry import se2, se3

__all__ = ["group", "pose7_to_pose", "pose_to_pose7", "se2", "se3"]

_GROUPS = {2: se2, 3: se3}


def group(dim: int) -> ModuleType:
    """Return the pose group of a dimension: :mod:`.se2` for 2, :mod:`.se3` for 3.

    Raises
    ------
    ValueError
        For any other ``dim``.
    """
    try:
        return _GROUPS[dim]
    except KeyError:
        raise ValueError(f"dimension must be 2 or 3, got {dim!r}") from None


def pose7_to_pose(pose7: np.ndarray, dim: int) -> np.ndarray:
    """ROS pose ``(x, y, z, qx, qy, qz, qw)`` to the internal pose of ``dim`` (normalized)."""
    return group(dim).from_pose7(pose7)


def pose_to_pose7(pose: np.ndarray, dim: int) -> np.ndarray:
    """Convert an internal pose of ``dim`` to a ROS pose ``(x, y, z, qx, qy, qz, qw)``."""
    return group(dim).to_pose7(pose)
