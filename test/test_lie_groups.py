"""SE(2) and SE(3) batch functions: group laws and conversions."""

import numpy as np
import pytest

from graph_slam_backend.geometry import se2, se3


def random_se2(rng, n):
    return np.column_stack([rng.normal(size=(n, 2)) * 3, rng.uniform(-np.pi, np.pi, n)])


def random_se3(rng, n):
    q = se3.normalize_quat(rng.normal(size=(n, 4)))
    return np.concatenate([rng.normal(size=(n, 3)) * 3, q], 1)


def same_se3(a, b, tol=1e-12):
    assert np.allclose(a[..., :3], b[..., :3], atol=tol)
    assert np.allclose(se3.canonical_quat(a[..., 3:]), se3.canonical_quat(b[..., 3:]), atol=tol)


def test_se2_group_laws():
    rng = np.random.default_rng(0)
    a, b, c = random_se2(rng, 50), random_se2(rng, 50), random_se2(rng, 50)
    assert np.allclose(se2.compose(se2.compose(a, b), c), se2.compose(a, se2.compose(b, c)))
    assert np.allclose(se2.compose(a, se2.inverse(a)), 0.0, atol=1e-12)
    assert np.allclose(se2.between(a, b), se2.compose(se2.inverse(a), b))
    m = se2.to_matrix(a) @ se2.to_matrix(b)
    assert np.allclose(se2.from_matrix(m), se2.compose(a, b))


def test_wrap_angle_range():
    theta = np.array([-3 * np.pi, -np.pi, np.pi, 2 * np.pi, 7.0])
    wrapped = se2.wrap_angle(theta)
    assert np.all(wrapped >= -np.pi) and np.all(wrapped < np.pi)
    assert np.allclose(np.cos(wrapped), np.cos(theta))
    assert np.allclose(np.sin(wrapped), np.sin(theta))


def test_se3_group_laws_and_matrices():
    rng = np.random.default_rng(1)
    a, b, c = random_se3(rng, 50), random_se3(rng, 50), random_se3(rng, 50)
    same_se3(se3.compose(se3.compose(a, b), c), se3.compose(a, se3.compose(b, c)), 1e-10)
    same_se3(se3.compose(a, se3.inverse(a)), se3.identity((50,)), 1e-12)
    same_se3(se3.between(a, b), se3.compose(se3.inverse(a), b), 1e-12)
    same_se3(se3.from_matrix(se3.to_matrix(a) @ se3.to_matrix(b)), se3.compose(a, b), 1e-10)


def test_quaternion_matrix_round_trip_every_branch():
    rng = np.random.default_rng(2)
    q = se3.normalize_quat(rng.normal(size=(400, 4)))
    # Rotations by ~pi about each axis exercise the x, y, z branches of matrix_to_quat.
    q = np.concatenate([q, [[1, 0, 0, 1e-9], [0, 1, 0, 0], [0, 0, 1, 1e-6]]])
    q = se3.normalize_quat(q)
    back = se3.matrix_to_quat(se3.quat_to_matrix(q))
    assert np.all(back[:, 3] >= 0)
    assert np.allclose(back, se3.canonical_quat(q), atol=1e-9)


@pytest.mark.parametrize("angle", [1e-9, 0.3, np.pi - 1e-6])
def test_rotation_vector_round_trip(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    q = se3.from_rotation_vector(axis * angle)
    assert np.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(se3.to_rotation_vector(q), axis * angle, atol=1e-9)
    r = se3.quat_to_matrix(q)
    assert np.isclose(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)), angle, atol=1e-6)


def test_retract_matches_g2o_vertex_update():
    rng = np.random.default_rng(3)
    x = random_se3(rng, 10)
    delta = rng.normal(size=(10, 6)) * 0.1
    w = np.sqrt(1 - np.sum(delta[:, 3:] ** 2, 1))[:, None]
    step = np.concatenate([delta[:, :3], delta[:, 3:], w], 1)
    same_se3(se3.retract(x, delta), se3.compose(x, step), 1e-12)
    y = random_se2(rng, 10)
    d2 = rng.normal(size=(10, 3))
    assert np.allclose(se2.retract(y, d2)[:, :2], y[:, :2] + d2[:, :2])
