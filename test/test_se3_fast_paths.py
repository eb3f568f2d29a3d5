"""The SE(3) fast paths give bit for bit the numbers of the batch formulas.

``geometry.se3`` computes cross products without ``np.cross``, builds rotation matrices by
assignment, and takes one pose ``(7,)`` through plain floats.  The references below are the
batch formulas as they were (``np.cross``, ``np.stack``); every result must be equal, not
merely close, also for single poses against rows of a batch.
"""

import numpy as np
import pytest

from graph_slam_backend.geometry import se3


def _ref_multiply(p, q):
    pv, pw, qv, qw = p[..., :3], p[..., 3:], q[..., :3], q[..., 3:]
    v = pw * qv + qw * pv + np.cross(pv, qv)
    w = pw * qw - np.sum(pv * qv, -1, keepdims=True)
    return np.concatenate([v, w], -1)


def _ref_rotate(q, v):
    qv, qw = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(qv, v)
    return v + qw * t + np.cross(qv, t)


def _conj(q):
    return np.concatenate([-q[..., :3], q[..., 3:]], -1)


def _ref_compose(a, b):
    t = a[..., :3] + _ref_rotate(a[..., 3:], b[..., :3])
    return np.concatenate([t, _ref_multiply(a[..., 3:], b[..., 3:])], -1)


def _ref_inverse(a):
    qi = _conj(a[..., 3:])
    return np.concatenate([-_ref_rotate(qi, a[..., :3]), qi], -1)


def _ref_between(a, b):
    qi = _conj(a[..., 3:])
    t = _ref_rotate(qi, b[..., :3] - a[..., :3])
    return np.concatenate([t, _ref_multiply(qi, b[..., 3:])], -1)


def _ref_matrix(q):
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    rows = [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def _poses(rng, n):
    """Poses over many magnitudes, some quaternions not quite unit, signs of w mixed."""
    t = rng.standard_normal((n, 3)) * 10.0 ** rng.uniform(-6, 4, (n, 1))
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[: n // 4] *= 1.0 + 1e-9 * rng.standard_normal((n // 4, 1))
    return np.concatenate([t, q], 1)


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(12)
    return _poses(rng, 400), _poses(rng, 400)


CASES = [(se3.compose, _ref_compose), (se3.between, _ref_between)]


@pytest.mark.parametrize(("fast", "ref"), CASES)
def test_binary_batch_and_single_are_the_reference_bit_for_bit(pairs, fast, ref):
    a, b = pairs
    expected = ref(a, b)
    np.testing.assert_array_equal(fast(a, b), expected)
    single = np.array([fast(a[i], b[i]) for i in range(a.shape[0])])
    np.testing.assert_array_equal(single, expected)
    # broadcasting: one pose against many, and lists as input
    np.testing.assert_array_equal(fast(a[0], b), ref(a[0][None], b))
    np.testing.assert_array_equal(fast(a[3].tolist(), b[5].tolist()), ref(a[3], b[5]))


def test_inverse_rotate_multiply_matrix_are_the_reference_bit_for_bit(pairs):
    a, b = pairs
    np.testing.assert_array_equal(se3.inverse(a), _ref_inverse(a))
    np.testing.assert_array_equal(np.array([se3.inverse(p) for p in a]), _ref_inverse(a))
    np.testing.assert_array_equal(se3.rotate(a[:, 3:], b[:, :3]), _ref_rotate(a[:, 3:], b[:, :3]))
    np.testing.assert_array_equal(se3.quat_multiply(a[:, 3:], b[:, 3:]),
                                  _ref_multiply(a[:, 3:], b[:, 3:]))
    np.testing.assert_array_equal(se3.quat_to_matrix(a[:, 3:]), _ref_matrix(a[:, 3:]))
    np.testing.assert_array_equal(se3.quat_to_matrix(a[0, 3:]), _ref_matrix(a[0, 3:]))
    grid = a[:12].reshape(3, 4, 7)
    np.testing.assert_array_equal(se3.quat_to_matrix(grid[..., 3:]), _ref_matrix(grid[..., 3:]))
    np.testing.assert_array_equal(se3.compose(grid, grid[0]), _ref_compose(grid, grid[0]))


def test_single_pose_paths_keep_non_finite_values():
    bad = np.array([np.nan, 0.0, np.inf, 0.0, 0.0, 0.0, 1.0])
    good = se3.identity()
    with np.errstate(invalid="ignore"):  # inf * 0 in the reference's np.cross
        for fast, ref in CASES:
            np.testing.assert_array_equal(fast(bad, good), ref(bad, good))
            np.testing.assert_array_equal(fast(good, bad), ref(good, bad))
        np.testing.assert_array_equal(se3.inverse(bad), _ref_inverse(bad))
    assert se3.compose(good, good).dtype == np.float64
