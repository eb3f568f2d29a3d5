"""Edge errors and analytic Jacobians against numerical ones: random, near identity, near pi."""

import numpy as np
import pytest

from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.solver import residuals

H = 1e-6


def numerical_jacobians(error_fn, retract, xi, xj, z, d):
    m = z.shape[0]
    a = np.zeros((m, d, d))
    b = np.zeros((m, d, d))
    for k in range(d):
        step = np.zeros((m, d))
        step[:, k] = H
        plus_i, minus_i = retract(xi, step), retract(xi, -step)
        plus_j, minus_j = retract(xj, step), retract(xj, -step)
        a[:, :, k] = (error_fn(plus_i, xj, z) - error_fn(minus_i, xj, z)) / (2 * H)
        b[:, :, k] = (error_fn(xi, plus_j, z) - error_fn(xi, minus_j, z)) / (2 * H)
    return a, b


def se2_cases(rng, case, m=40):
    if case == "random":
        def pose():
            return np.column_stack([rng.normal(size=(m, 2)) * 3, rng.uniform(-np.pi, np.pi, m)])
        return pose(), pose(), pose()
    if case == "identity":
        xi = np.column_stack([rng.normal(size=(m, 2)) * 1e-3, rng.normal(size=m) * 1e-3])
        xj = xi + rng.normal(size=(m, 3)) * 1e-3
        return xi, xj, se2.between(xi, xj) + rng.normal(size=(m, 3)) * 1e-4
    # theta near +-pi: poses on both sides of the wrap, small errors.
    xi = np.column_stack([rng.normal(size=(m, 2)), np.pi - 1e-3 * rng.random(m)])
    xj = np.column_stack([rng.normal(size=(m, 2)), -np.pi + 1e-3 * rng.random(m)])
    z = se2.between(xi, xj)
    z[:, 2] = se2.wrap_angle(z[:, 2] + rng.normal(size=m) * 1e-4)
    return xi, xj, z


def se3_pose(rng, m, angle=None, scale=3.0):
    axis = rng.normal(size=(m, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angles = rng.uniform(0, np.pi, m) if angle is None else np.full(m, angle)
    return np.concatenate([rng.normal(size=(m, 3)) * scale,
                           se3.from_rotation_vector(axis * angles[:, None])], 1)


def se3_cases(rng, case, m=40):
    if case == "random":
        return se3_pose(rng, m), se3_pose(rng, m), se3_pose(rng, m)
    if case == "identity":
        xi = se3_pose(rng, m, 1e-3, 1e-3)
        xj = se3.compose(xi, se3_pose(rng, m, 1e-3, 1e-3))
        return xi, xj, se3.compose(se3.between(xi, xj), se3_pose(rng, m, 1e-4, 1e-4))
    # Poses rotated by nearly pi; the measurement nearly explains them.
    xi = se3_pose(rng, m, np.pi - 1e-4)
    xj = se3_pose(rng, m, np.pi - 1e-4)
    return xi, xj, se3.compose(se3.between(xi, xj), se3_pose(rng, m, 1e-3, 1e-3))


#: dim -> (cases, linearize, errors, retract, tangent size, tolerance)
JACOBIAN_CASES = {
    2: (se2_cases, residuals.linearize_se2, residuals.errors_se2, se2.retract, 3, 1e-7),
    3: (se3_cases, residuals.linearize_se3, residuals.errors_se3, se3.retract, 6, 1e-6),
}


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("case", ["random", "identity", "near_pi"])
def test_jacobians_match_numerical_ones(dim, case):
    cases, linearize, errors, retract, d, tolerance = JACOBIAN_CASES[dim]
    xi, xj, z = cases(np.random.default_rng(8 + dim), case)
    e, a, b = linearize(xi, xj, z)
    a_num, b_num = numerical_jacobians(errors, retract, xi, xj, z, d)
    assert np.allclose(e, errors(xi, xj, z))
    assert np.abs(a - a_num).max() < tolerance
    assert np.abs(b - b_num).max() < tolerance


def test_se3_error_is_g2o_quaternion_vector_with_positive_w():
    rng = np.random.default_rng(12)
    xi, xj, z = se3_cases(rng, "random")
    e = residuals.errors_se3(xi, xj, z)
    delta = se3.compose(se3.inverse(z), se3.compose(se3.inverse(xi), xj))
    q = delta[:, 3:] * np.sign(delta[:, 6:7])
    assert np.allclose(e[:, :3], delta[:, :3])
    assert np.allclose(e[:, 3:], q[:, :3])


def test_se2_error_matches_definition():
    rng = np.random.default_rng(13)
    xi, xj, z = se2_cases(rng, "random")
    expected = se2.from_matrix(np.linalg.inv(se2.to_matrix(z)) @ np.linalg.inv(se2.to_matrix(xi))
                               @ se2.to_matrix(xj))
    e = residuals.errors_se2(xi, xj, z)
    assert np.allclose(e[:, :2], expected[:, :2])
    assert np.allclose(se2.wrap_angle(e[:, 2] - expected[:, 2]), 0.0, atol=1e-12)
