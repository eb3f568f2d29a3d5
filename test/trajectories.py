"""Trajectories the back-end tests share (not a test module)."""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import se2, se3


def linear_trajectory(n, dim, dt=0.05):
    """Constant linear and angular velocity about a fixed axis: interpolation is exact."""
    t = np.arange(n) * dt
    if dim == 2:
        return np.stack([0.5 + 0.8 * t, -0.2 + 0.3 * t, se2.wrap_angle(0.1 + 0.6 * t)], -1)
    pos = np.stack([0.5 + 0.8 * t, -0.2 + 0.3 * t, 0.1 * t], -1)
    axis = np.array([0.2, -0.3, 0.9]) / np.linalg.norm([0.2, -0.3, 0.9])
    return np.concatenate([pos, se3.from_rotation_vector(np.outer(0.6 * t, axis))], -1)
