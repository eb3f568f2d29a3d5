"""Batch-first SE(2) functions on poses ``(x, y, theta)``.

See :mod:`graph_slam_backend.geometry.conventions` for the conventions.
"""

import numpy as np


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``.

    Parameters
    ----------
    theta : np.ndarray
        Angles in radians, any shape.

    Returns
    -------
    np.ndarray
        The same angles wrapped.

    """
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def rotation_matrix(theta: np.ndarray) -> np.ndarray:
    """Return the 2x2 rotation matrices of angles, shape ``(..., 2, 2)``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Compose poses, ``a * b``.

    Parameters
    ----------
    a, b : np.ndarray
        Poses, shape ``(..., 3)``; broadcast against each other.

    Returns
    -------
    np.ndarray
        ``a * b``, shape ``(..., 3)``.

    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], -1)


def inverse(a: np.ndarray) -> np.ndarray:
    """Invert poses, shape ``(..., 3)``."""
    a = np.asarray(a, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], -1)


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return ``a^-1 * b``, the pose of ``b`` in the frame of ``a``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack(
        [c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], -1
    )


def to_matrix(a: np.ndarray) -> np.ndarray:
    """Return homogeneous 3x3 matrices of poses, shape ``(..., 3, 3)``."""
    a = np.asarray(a, float)
    out = np.zeros(a.shape[:-1] + (3, 3))
    out[..., :2, :2] = rotation_matrix(a[..., 2])
    out[..., :2, 2] = a[..., :2]
    out[..., 2, 2] = 1.0
    return out


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Return poses from homogeneous 3x3 matrices, shape ``(..., 3)``."""
    m = np.asarray(m, float)
    return np.stack([m[..., 0, 2], m[..., 1, 2], np.arctan2(m[..., 1, 0], m[..., 0, 0])], -1)


def retract(a: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Apply tangent increments the way g2o's ``VertexSE2`` does (component-wise)."""
    out = np.asarray(a, float) + delta
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def identity(shape: tuple = ()) -> np.ndarray:
    """Return identity poses of the given batch shape."""
    return np.zeros(tuple(shape) + (3,))
