"""``between(O_keyframe, O)`` in plain floats: the odometry intake's per-message relative pose.

A keyframe's odometry pose is turned once into a *reference* (a tuple of floats); each
message's pose relative to it is then a handful of float operations, cheaper than numpy on
one pose.  2D: ``(x, y, theta)``; 3D: ``(x, y, z, qx, qy, qz, qw)``, as everywhere.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["RELATIVE", "REFERENCE", "Reference"]

Reference = tuple[float, ...]


def _reference_2d(p: list[float]) -> Reference:
    return (math.cos(p[2]), math.sin(p[2]), p[0], p[1], p[2])


def _reference_3d(p: list[float]) -> Reference:
    return (p[0], p[1], p[2], -p[3], -p[4], -p[5], p[6])


def _relative_2d(p: list[float], r: Reference) -> np.ndarray:
    c, s, x0, y0, th0 = r
    dx, dy = p[0] - x0, p[1] - y0
    dth = (p[2] - th0 + math.pi) % (2.0 * math.pi) - math.pi
    return np.array([c * dx + s * dy, -s * dx + c * dy, dth])


def _relative_3d(p: list[float], r: Reference) -> np.ndarray:
    x0, y0, z0, ax, ay, az, aw = r  # (ax, ay, az, aw) = conjugate of the keyframe's q
    vx, vy, vz = p[0] - x0, p[1] - y0, p[2] - z0
    # rotate v by the conjugate quaternion: v + 2w (u x v) + 2 u x (u x v)
    cx, cy, cz = ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx
    tx = vx + 2.0 * (aw * cx + ay * cz - az * cy)
    ty = vy + 2.0 * (aw * cy + az * cx - ax * cz)
    tz = vz + 2.0 * (aw * cz + ax * cy - ay * cx)
    bx, by, bz, bw = p[3], p[4], p[5], p[6]
    return np.array([
        tx, ty, tz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


#: Plain-float form of a keyframe's odometry pose (from ``pose.tolist()``), by dimension.
REFERENCE = {2: _reference_2d, 3: _reference_3d}
#: ``between(O_keyframe, O)`` from that form and ``O.tolist()``, by dimension.
RELATIVE = {2: _relative_2d, 3: _relative_3d}
