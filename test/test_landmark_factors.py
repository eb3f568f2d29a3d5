"""Pose-point observations and pose priors: analytic Jacobians against numerical ones.

Checked near identity and near theta = pi (2D yaw, 3D rotation angle), batched over many
factors at once, with and without a sensor offset.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.solver.point_factors import (
    bearing_range_terms,
    observation_estimate,
    observation_terms,
)
from graph_slam_backend.solver.prior_factors import pose_prior_terms, position_prior_terms

EPS = 1e-6


def _poses(dim: int, rng: np.random.Generator, near_pi: bool, k: int) -> np.ndarray:
    if dim == 2:
        theta = (np.pi - 1e-3 * rng.random(k)) if near_pi else 1e-3 * rng.standard_normal(k)
        return np.column_stack([rng.normal(size=(k, 2)), theta])
    axis = rng.normal(size=(k, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = (np.pi - 1e-3 * rng.random(k)) if near_pi else 1e-3 * rng.random(k)
    return np.column_stack([rng.normal(size=(k, 3)),
                            se3.from_rotation_vector(axis * angle[:, None])])


def _retract(dim: int, x: np.ndarray, d: np.ndarray) -> np.ndarray:
    return se2.retract(x, d) if dim == 2 else se3.retract(x, d)


def _numeric(fn, x: np.ndarray, size: int, retract) -> np.ndarray:  # noqa: ANN001
    """Central differences of ``fn(x)`` over ``size`` increments, per factor."""
    cols = []
    for c in range(size):
        d = np.zeros((x.shape[0], size))
        d[:, c] = EPS
        cols.append((fn(retract(x, d)) - fn(retract(x, -d))) / (2 * EPS))
    return np.stack(cols, -1)


def _offsets(rng: np.random.Generator, k: int, identity: bool) -> np.ndarray:
    if identity:
        return np.tile([0, 0, 0, 0, 0, 0, 1.0], (k, 1))
    q = rng.normal(size=(k, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.column_stack([rng.normal(size=(k, 3)), q])


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("near_pi", [False, True])
@pytest.mark.parametrize("identity_offset", [True, False])
def test_observation_jacobians(dim: int, near_pi: bool, identity_offset: bool) -> None:
    rng = np.random.default_rng(7 + dim + 2 * near_pi)
    k = 40
    poses = _poses(dim, rng, near_pi, k)
    points = rng.normal(scale=3.0, size=(k, dim))
    z = rng.normal(size=(k, dim))
    offset = _offsets(rng, k, identity_offset)
    idx = np.arange(k)
    _, j_pose, j_point = observation_terms(dim, poses, points, idx, idx, z, offset)
    d = 3 if dim == 2 else 6
    num_pose = _numeric(lambda x: observation_terms(dim, x, points, idx, idx, z, offset,
                                                    False)[0],
                        poses, d, lambda x, dd: _retract(dim, x, dd))
    num_point = _numeric(lambda p: observation_terms(dim, poses, p, idx, idx, z, offset,
                                                     False)[0],
                         points, dim, lambda p, dd: p + dd)
    np.testing.assert_allclose(j_pose, num_pose, atol=1e-6)
    np.testing.assert_allclose(j_point, num_point, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_observation_of_its_own_estimate_is_zero(dim: int) -> None:
    rng = np.random.default_rng(3)
    k = 10
    poses = _poses(dim, rng, False, k)
    z = rng.normal(size=(k, dim))
    offset = _offsets(rng, k, dim == 2)
    idx = np.arange(k)
    points = observation_estimate(dim, poses, idx, z, offset)
    e, _, _ = observation_terms(dim, poses, points, idx, idx, z, offset, False)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("near_pi", [False, True])
@pytest.mark.parametrize("identity_offset", [True, False])
def test_pose_prior_jacobians(dim: int, near_pi: bool, identity_offset: bool) -> None:
    rng = np.random.default_rng(11 + dim + 2 * near_pi)
    k = 40
    poses = _poses(dim, rng, near_pi, k)
    # the measurement near the pose, so the error is small (and near pi apart in rotation)
    z = _retract(dim, poses, 1e-2 * rng.normal(size=(k, 3 if dim == 2 else 6)))
    offset = _offsets(rng, k, identity_offset or dim == 2)
    if dim == 3:
        z = se3.compose(z, offset)
    idx = np.arange(k)
    e, j = pose_prior_terms(dim, poses, idx, z, offset)
    assert np.abs(e).max() < 0.5
    num = _numeric(lambda x: pose_prior_terms(dim, x, idx, z, offset, False)[0], poses,
                   j.shape[-1], lambda x, dd: _retract(dim, x, dd))
    np.testing.assert_allclose(j, num, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("near_pi", [False, True])
def test_position_prior_jacobians(dim: int, near_pi: bool) -> None:
    rng = np.random.default_rng(5 + dim)
    k = 30
    poses = _poses(dim, rng, near_pi, k)
    z = rng.normal(size=(k, dim))
    idx = np.arange(k)
    _, j = position_prior_terms(dim, poses, idx, z)
    num = _numeric(lambda x: position_prior_terms(dim, x, idx, z, False)[0], poses,
                   j.shape[-1], lambda x, dd: _retract(dim, x, dd))
    np.testing.assert_allclose(j, num, atol=1e-6)


@pytest.mark.parametrize("near_pi", [False, True])
def test_bearing_range_jacobians(near_pi: bool) -> None:
    rng = np.random.default_rng(21 + near_pi)
    k = 40
    poses = _poses(2, rng, near_pi, k)
    points = poses[:, :2] + rng.uniform(1.0, 5.0, (k, 1)) * rng.normal(size=(k, 2))
    z = np.column_stack([rng.uniform(-np.pi, np.pi, k), rng.uniform(1, 5, k)])
    idx = np.arange(k)
    _, j_pose, j_point = bearing_range_terms(poses, points, idx, idx, z)
    num_pose = _numeric(lambda x: bearing_range_terms(x, points, idx, idx, z, False)[0],
                        poses, 3, lambda x, dd: _retract(2, x, dd))
    num_point = _numeric(lambda p: bearing_range_terms(poses, p, idx, idx, z, False)[0],
                         points, 2, lambda p, dd: p + dd)
    # the bearing error wraps: compare derivatives away from the wrap point
    np.testing.assert_allclose(j_pose, num_pose, atol=1e-5)
    np.testing.assert_allclose(j_point, num_point, atol=1e-5)


def test_bearing_range_at_zero_range_is_finite() -> None:
    poses = np.zeros((1, 3))
    e, j_pose, j_point = bearing_range_terms(poses, np.zeros((1, 2)), np.zeros(1, int),
                                             np.zeros(1, int), np.array([[0.1, 1.0]]))
    assert np.all(np.isfinite(e)) and not j_pose.any() and not j_point.any()
