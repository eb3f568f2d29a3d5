"""Compiled (numba) edge errors, Jacobians, weighted squares and SE(3) retraction.

The same formulas as :mod:`~graph_slam_backend.solver.residuals` (the reference), one loop
over the edges (or poses) with the poses gathered inside it; see
:mod:`~graph_slam_backend.solver.compiled_kernels` for the whole kernel layer.
"""

from __future__ import annotations

import math

import numpy as np

from graph_slam_backend.solver.jit import jit as _jit


@_jit
def _quat_mul(px, py, pz, pw, qx, qy, qz, qw):  # noqa: ANN001, ANN202 - scalars
    """Hamilton product ``p * q`` (xyzw), as ``se3.quat_multiply``."""
    return (pw * qx + qw * px + (py * qz - pz * qy),
            pw * qy + qw * py + (pz * qx - px * qz),
            pw * qz + qw * pz + (px * qy - py * qx),
            pw * qw - (px * qx + py * qy + pz * qz))


@_jit
def _rotate(qx, qy, qz, qw, vx, vy, vz):  # noqa: ANN001, ANN202 - scalars
    """Rotate ``v`` by the unit quaternion ``q``, as ``se3.rotate``."""
    tx, ty, tz = 2.0 * (qy * vz - qz * vy), 2.0 * (qz * vx - qx * vz), 2.0 * (qx * vy - qy * vx)
    return (vx + qw * tx + (qy * tz - qz * ty), vy + qw * ty + (qz * tx - qx * tz),
            vz + qw * tz + (qx * ty - qy * tx))


@_jit
def _quat_to_matrix(x, y, z, w, out):  # noqa: ANN001, ANN202
    """Write the rotation matrix of ``(x, y, z, w)`` into ``out`` (3x3), as ``se3``."""
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    out[0, 0], out[0, 1], out[0, 2] = 1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)
    out[1, 0], out[1, 1], out[1, 2] = 2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)
    out[2, 0], out[2, 1], out[2, 2] = 2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)


@_jit
def _skew(x, y, z, out):  # noqa: ANN001, ANN202
    """Write ``[v]x`` into ``out`` (3x3)."""
    out[0, 0], out[0, 1], out[0, 2] = 0.0, -z, y
    out[1, 0], out[1, 1], out[1, 2] = z, 0.0, -x
    out[2, 0], out[2, 1], out[2, 2] = -y, x, 0.0


@_jit
def _outputs(m, d, jacobians):  # noqa: ANN001, ANN202
    """Return the error array ``(m, d)`` and zeroed ``A, B`` (``(m, d, d)``, or ``m = 0``)."""
    k = m if jacobians else 0
    return np.empty((m, d)), np.zeros((k, d, d)), np.zeros((k, d, d))


@_jit
def se2_edges(poses, edge_i, edge_j, z, jacobians):  # noqa: ANN001, ANN201
    """Return ``EDGE_SE2`` errors ``(M, 3)`` and ``A, B`` (``(M, 3, 3)``, or ``(0, 3, 3)``)."""
    m = z.shape[0]
    e, a, b = _outputs(m, 3, jacobians)
    two_pi = 2.0 * np.pi
    for n in range(m):
        i, j = edge_i[n], edge_j[n]
        ci, si = math.cos(poses[i, 2]), math.sin(poses[i, 2])
        cz, sz = math.cos(z[n, 2]), math.sin(z[n, 2])
        dx, dy = poses[j, 0] - poses[i, 0], poses[j, 1] - poses[i, 1]
        c, s = ci * cz - si * sz, si * cz + ci * sz
        e[n, 0] = c * dx + s * dy - (cz * z[n, 0] + sz * z[n, 1])
        e[n, 1] = -s * dx + c * dy - (-sz * z[n, 0] + cz * z[n, 1])
        e[n, 2] = (poses[j, 2] - poses[i, 2] - z[n, 2] + np.pi) % two_pi - np.pi
        if jacobians:
            b[n, 0, 0], b[n, 0, 1], b[n, 1, 0], b[n, 1, 1], b[n, 2, 2] = c, s, -s, c, 1.0
            a[n, 0, 0], a[n, 0, 1], a[n, 1, 0], a[n, 1, 1], a[n, 2, 2] = -c, -s, s, -c, -1.0
            a[n, 0, 2] = -s * dx + c * dy
            a[n, 1, 2] = -c * dx - s * dy
    return e, a, b


@_jit
def _se3_jacobians(n, tex, tey, tez, vx, vy, vz, w, zt, zq, a, b, m1, m2):  # noqa: ANN001, ANN202
    """Write edge ``n``'s ``A, B`` (see ``residuals.linearize_se3``); ``m1, m2`` scratch."""
    _quat_to_matrix(vx, vy, vz, w, m1)
    for r in range(3):
        for c in range(3):
            b[n, r, c] = m1[r, c]
    _quat_to_matrix(zq[0], zq[1], zq[2], zq[3], m1)  # R_z; R_z^T[r, c] = m1[c, r]
    b[n, 3, 3], b[n, 3, 4], b[n, 3, 5] = w, -vz, vy
    b[n, 4, 3], b[n, 4, 4], b[n, 4, 5] = vz, w, -vx
    b[n, 5, 3], b[n, 5, 4], b[n, 5, 5] = -vy, vx, w
    _skew(tex, tey, tez, m2)  # [t_E]x
    for r in range(3):
        for c in range(3):
            a[n, r, c] = -m1[c, r]
            left = m2[r, 0] * m1[c, 0] + m2[r, 1] * m1[c, 1] + m2[r, 2] * m1[c, 2]
            a[n, r, 3 + c] = left
    _skew(zt[0], zt[1], zt[2], m2)  # [t_z]x
    for r in range(3):
        for c in range(3):
            right = m1[0, r] * m2[0, c] + m1[1, r] * m2[1, c] + m1[2, r] * m2[2, c]
            a[n, r, 3 + c] = 2.0 * (a[n, r, 3 + c] + right)
    _skew(-vx, -vy, -vz, m2)  # w I - [v]x = w I + [-v]x
    for r in range(3):
        m2[r, r] = w
    for r in range(3):
        for c in range(3):
            a[n, 3 + r, 3 + c] = -(m2[r, 0] * m1[c, 0] + m2[r, 1] * m1[c, 1]
                                   + m2[r, 2] * m1[c, 2])


@_jit
def se3_edges(poses, edge_i, edge_j, z, jacobians):  # noqa: ANN001, ANN201
    """Return ``EDGE_SE3:QUAT`` errors ``(M, 6)`` and ``A, B`` (``(M, 6, 6)`` or empty)."""
    m = z.shape[0]
    e, a, b = _outputs(m, 6, jacobians)
    m1 = np.empty((3, 3))
    m2 = np.empty((3, 3))
    for n in range(m):
        i, j = edge_i[n], edge_j[n]
        ax, ay, az, aw = -poses[i, 3], -poses[i, 4], -poses[i, 5], poses[i, 6]
        tx, ty, tz = _rotate(ax, ay, az, aw, poses[j, 0] - poses[i, 0],
                             poses[j, 1] - poses[i, 1], poses[j, 2] - poses[i, 2])
        qx, qy, qz, qw = _quat_mul(ax, ay, az, aw, poses[j, 3], poses[j, 4], poses[j, 5],
                                   poses[j, 6])
        zx, zy, zz, zw = -z[n, 3], -z[n, 4], -z[n, 5], z[n, 6]
        ex, ey, ez = _rotate(zx, zy, zz, zw, tx - z[n, 0], ty - z[n, 1], tz - z[n, 2])
        vx, vy, vz, w = _quat_mul(zx, zy, zz, zw, qx, qy, qz, qw)
        if w < 0.0:
            vx, vy, vz, w = -vx, -vy, -vz, -w
        e[n, 0], e[n, 1], e[n, 2], e[n, 3], e[n, 4], e[n, 5] = ex, ey, ez, vx, vy, vz
        if jacobians:
            _se3_jacobians(n, ex, ey, ez, vx, vy, vz, w, z[n, :3], z[n, 3:], a, b, m1, m2)
    return e, a, b


@_jit
def weighted_squares(errors, information):  # noqa: ANN001, ANN201
    """Return ``e^T Omega e`` per edge, shape ``(M,)``."""
    m, d = errors.shape[0], errors.shape[1]
    out = np.empty(m)
    for n in range(m):
        total = 0.0
        for r in range(d):
            row = 0.0
            for c in range(d):
                row += information[n, r, c] * errors[n, c]
            total += errors[n, r] * row
        out[n] = total
    return out


@_jit
def se3_retract(poses, delta):  # noqa: ANN001, ANN201
    """Return ``X * v2t(delta)`` per pose, renormalized (as ``se3.retract``)."""
    out = np.empty_like(poses)
    for n in range(poses.shape[0]):
        vx, vy, vz = delta[n, 3], delta[n, 4], delta[n, 5]
        n2 = vx * vx + vy * vy + vz * vz
        if n2 > 1.0:
            scale = 1.0 / math.sqrt(n2)
            vx, vy, vz = vx * scale, vy * scale, vz * scale
        w = math.sqrt(max(1.0 - (vx * vx + vy * vy + vz * vz), 0.0))
        qx, qy, qz, qw = poses[n, 3], poses[n, 4], poses[n, 5], poses[n, 6]
        tx, ty, tz = _rotate(qx, qy, qz, qw, delta[n, 0], delta[n, 1], delta[n, 2])
        out[n, 0], out[n, 1], out[n, 2] = poses[n, 0] + tx, poses[n, 1] + ty, poses[n, 2] + tz
        rx, ry, rz, rw = _quat_mul(qx, qy, qz, qw, vx, vy, vz, w)
        norm = math.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
        out[n, 3], out[n, 4], out[n, 5], out[n, 6] = rx / norm, ry / norm, rz / norm, rw / norm
    return out
