# Edge errors, Jacobians, weighted squares and SE(3) retraction: one loop over the edges
# (included by loops.pyx).  The same formulas as solver/residuals.py (the numpy reference and
# fallback), edge by edge with the poses gathered inside the loop: no temporaries, no
# per-call overhead of batched numpy.

from libc.math cimport M_PI, copysign, cos, fmod, sin, sqrt
from libc.stdint cimport int64_t

import numpy as np


cdef inline void _quat_mul(double px, double py, double pz, double pw, double qx, double qy,
                           double qz, double qw, double* out) noexcept nogil:
    """Hamilton product ``p * q`` (xyzw), as ``se3.quat_multiply``."""
    out[0] = pw * qx + qw * px + (py * qz - pz * qy)
    out[1] = pw * qy + qw * py + (pz * qx - px * qz)
    out[2] = pw * qz + qw * pz + (px * qy - py * qx)
    out[3] = pw * qw - (px * qx + py * qy + pz * qz)


cdef inline void _rotate(double qx, double qy, double qz, double qw, double vx, double vy,
                         double vz, double* out) noexcept nogil:
    """Rotate ``v`` by the unit quaternion ``q``, as ``se3.rotate``."""
    cdef double tx = 2.0 * (qy * vz - qz * vy)
    cdef double ty = 2.0 * (qz * vx - qx * vz)
    cdef double tz = 2.0 * (qx * vy - qy * vx)
    out[0] = vx + qw * tx + (qy * tz - qz * ty)
    out[1] = vy + qw * ty + (qz * tx - qx * tz)
    out[2] = vz + qw * tz + (qx * ty - qy * tx)


cdef inline void _quat_to_matrix(double x, double y, double z, double w,
                                 double[:, ::1] out) noexcept nogil:
    """Write the rotation matrix of ``(x, y, z, w)`` into ``out`` (3x3), as ``se3``."""
    cdef double xx = x * x, yy = y * y, zz = z * z
    cdef double xy = x * y, xz = x * z, yz = y * z, wx = w * x, wy = w * y, wz = w * z
    out[0, 0] = 1 - 2 * (yy + zz)
    out[0, 1] = 2 * (xy - wz)
    out[0, 2] = 2 * (xz + wy)
    out[1, 0] = 2 * (xy + wz)
    out[1, 1] = 1 - 2 * (xx + zz)
    out[1, 2] = 2 * (yz - wx)
    out[2, 0] = 2 * (xz - wy)
    out[2, 1] = 2 * (yz + wx)
    out[2, 2] = 1 - 2 * (xx + yy)


cdef inline void _skew(double x, double y, double z, double[:, ::1] out) noexcept nogil:
    """Write ``[v]x`` into ``out`` (3x3)."""
    out[0, 0] = 0.0
    out[0, 1] = -z
    out[0, 2] = y
    out[1, 0] = z
    out[1, 1] = 0.0
    out[1, 2] = -x
    out[2, 0] = -y
    out[2, 1] = x
    out[2, 2] = 0.0


cdef inline double _wrap(double angle) noexcept nogil:
    """Return ``(angle + pi) % 2 pi - pi`` with Python's (and numpy's) floor modulo."""
    cdef double two_pi = 2.0 * M_PI
    cdef double r = fmod(angle + M_PI, two_pi)  # then Python's sign rule, as numpy's %
    if r != 0.0:
        if r < 0.0:
            r = r + two_pi
    else:
        r = copysign(0.0, two_pi)
    return r - M_PI


def _outputs(Py_ssize_t m, Py_ssize_t d, bint jacobians):
    """Return the error array ``(m, d)`` and zeroed ``A, B`` (``(m, d, d)``, or ``m = 0``)."""
    k = m if jacobians else 0
    return np.empty((m, d)), np.zeros((k, d, d)), np.zeros((k, d, d))


def se2_edges(const double[:, ::1] poses, const int64_t[::1] edge_i,
              const int64_t[::1] edge_j, const double[:, ::1] z, bint jacobians):
    """Return ``EDGE_SE2`` errors ``(M, 3)`` and ``A, B`` (``(M, 3, 3)``, or ``(0, 3, 3)``)."""
    cdef Py_ssize_t m = z.shape[0], n, i, j
    e_out, a_out, b_out = _outputs(m, 3, jacobians)
    cdef double[:, ::1] e = e_out
    cdef double[:, :, ::1] a = a_out, b = b_out
    cdef double ci, si, cz, sz, dx, dy, c, s
    with nogil:
        for n in range(m):
            i = edge_i[n]
            j = edge_j[n]
            ci = cos(poses[i, 2])
            si = sin(poses[i, 2])
            cz = cos(z[n, 2])
            sz = sin(z[n, 2])
            dx = poses[j, 0] - poses[i, 0]
            dy = poses[j, 1] - poses[i, 1]
            c = ci * cz - si * sz
            s = si * cz + ci * sz
            e[n, 0] = c * dx + s * dy - (cz * z[n, 0] + sz * z[n, 1])
            e[n, 1] = -s * dx + c * dy - (-sz * z[n, 0] + cz * z[n, 1])
            e[n, 2] = _wrap(poses[j, 2] - poses[i, 2] - z[n, 2])
            if jacobians:
                b[n, 0, 0] = c
                b[n, 0, 1] = s
                b[n, 1, 0] = -s
                b[n, 1, 1] = c
                b[n, 2, 2] = 1.0
                a[n, 0, 0] = -c
                a[n, 0, 1] = -s
                a[n, 1, 0] = s
                a[n, 1, 1] = -c
                a[n, 2, 2] = -1.0
                a[n, 0, 2] = -s * dx + c * dy
                a[n, 1, 2] = -c * dx - s * dy
    return e_out, a_out, b_out


cdef void _se3_jacobians(Py_ssize_t n, double tex, double tey, double tez, double vx,
                         double vy, double vz, double w, const double[:, ::1] z,
                         double[:, :, ::1] a, double[:, :, ::1] b, double[:, ::1] m1,
                         double[:, ::1] m2) noexcept nogil:
    """Write edge ``n``'s ``A, B`` (see ``residuals.linearize_se3``); ``m1, m2`` scratch."""
    cdef Py_ssize_t r, c
    cdef double left, right
    _quat_to_matrix(vx, vy, vz, w, m1)
    for r in range(3):
        for c in range(3):
            b[n, r, c] = m1[r, c]
    _quat_to_matrix(z[n, 3], z[n, 4], z[n, 5], z[n, 6], m1)  # R_z; R_z^T[r, c] = m1[c, r]
    b[n, 3, 3] = w
    b[n, 3, 4] = -vz
    b[n, 3, 5] = vy
    b[n, 4, 3] = vz
    b[n, 4, 4] = w
    b[n, 4, 5] = -vx
    b[n, 5, 3] = -vy
    b[n, 5, 4] = vx
    b[n, 5, 5] = w
    _skew(tex, tey, tez, m2)  # [t_E]x
    for r in range(3):
        for c in range(3):
            a[n, r, c] = -m1[c, r]
            left = m2[r, 0] * m1[c, 0] + m2[r, 1] * m1[c, 1] + m2[r, 2] * m1[c, 2]
            a[n, r, 3 + c] = left
    _skew(z[n, 0], z[n, 1], z[n, 2], m2)  # [t_z]x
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


def se3_edges(const double[:, ::1] poses, const int64_t[::1] edge_i,
              const int64_t[::1] edge_j, const double[:, ::1] z, bint jacobians):
    """Return ``EDGE_SE3:QUAT`` errors ``(M, 6)`` and ``A, B`` (``(M, 6, 6)`` or empty)."""
    cdef Py_ssize_t m = z.shape[0], n, i, j
    e_out, a_out, b_out = _outputs(m, 6, jacobians)
    cdef double[:, ::1] e = e_out
    cdef double[:, :, ::1] a = a_out, b = b_out
    cdef double[:, ::1] m1 = np.empty((3, 3)), m2 = np.empty((3, 3))
    cdef double ax, ay, az, aw, zx, zy, zz, zw, vx, vy, vz, w
    cdef double t[3]
    cdef double q[4]
    cdef double err[3]
    cdef double v[4]
    with nogil:
        for n in range(m):
            i = edge_i[n]
            j = edge_j[n]
            ax = -poses[i, 3]
            ay = -poses[i, 4]
            az = -poses[i, 5]
            aw = poses[i, 6]
            _rotate(ax, ay, az, aw, poses[j, 0] - poses[i, 0], poses[j, 1] - poses[i, 1],
                    poses[j, 2] - poses[i, 2], t)
            _quat_mul(ax, ay, az, aw, poses[j, 3], poses[j, 4], poses[j, 5], poses[j, 6], q)
            zx = -z[n, 3]
            zy = -z[n, 4]
            zz = -z[n, 5]
            zw = z[n, 6]
            _rotate(zx, zy, zz, zw, t[0] - z[n, 0], t[1] - z[n, 1], t[2] - z[n, 2], err)
            _quat_mul(zx, zy, zz, zw, q[0], q[1], q[2], q[3], v)
            vx, vy, vz, w = v[0], v[1], v[2], v[3]
            if w < 0.0:
                vx, vy, vz, w = -vx, -vy, -vz, -w
            e[n, 0] = err[0]
            e[n, 1] = err[1]
            e[n, 2] = err[2]
            e[n, 3] = vx
            e[n, 4] = vy
            e[n, 5] = vz
            if jacobians:
                _se3_jacobians(n, err[0], err[1], err[2], vx, vy, vz, w, z, a, b, m1, m2)
    return e_out, a_out, b_out


def weighted_squares(const double[:, ::1] errors, const double[:, :, ::1] information):
    """Return ``e^T Omega e`` per edge, shape ``(M,)``."""
    cdef Py_ssize_t m = errors.shape[0], d = errors.shape[1], n, r, c
    out_array = np.empty(m)
    cdef double[::1] out = out_array
    cdef double total, row
    with nogil:
        for n in range(m):
            total = 0.0
            for r in range(d):
                row = 0.0
                for c in range(d):
                    row = row + information[n, r, c] * errors[n, c]
                total = total + errors[n, r] * row
            out[n] = total
    return out_array


def se3_retract(const double[:, ::1] poses, const double[:, ::1] delta):
    """Return ``X * v2t(delta)`` per pose, renormalized (as ``se3.retract``)."""
    out_array = np.empty((poses.shape[0], poses.shape[1]))
    cdef double[:, ::1] out = out_array
    cdef Py_ssize_t n
    cdef double vx, vy, vz, n2, scale, w, qx, qy, qz, qw, norm
    cdef double t[3]
    cdef double r[4]
    with nogil:
        for n in range(poses.shape[0]):
            vx = delta[n, 3]
            vy = delta[n, 4]
            vz = delta[n, 5]
            n2 = vx * vx + vy * vy + vz * vz
            if n2 > 1.0:
                scale = 1.0 / sqrt(n2)
                vx, vy, vz = vx * scale, vy * scale, vz * scale
            w = sqrt(max(1.0 - (vx * vx + vy * vy + vz * vz), 0.0))
            qx, qy, qz, qw = poses[n, 3], poses[n, 4], poses[n, 5], poses[n, 6]
            _rotate(qx, qy, qz, qw, delta[n, 0], delta[n, 1], delta[n, 2], t)
            out[n, 0] = poses[n, 0] + t[0]
            out[n, 1] = poses[n, 1] + t[1]
            out[n, 2] = poses[n, 2] + t[2]
            _quat_mul(qx, qy, qz, qw, vx, vy, vz, w, r)
            norm = sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
            out[n, 3] = r[0] / norm
            out[n, 4] = r[1] / norm
            out[n, 5] = r[2] / norm
            out[n, 6] = r[3] / norm
    return out_array
