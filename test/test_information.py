"""Tests of graph_slam_backend.noise.information (covariance <-> information)."""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.noise.information import (
    DEFAULT_UNUSED_VARIANCE,
    INDICES_2D,
    J_DIAG,
    CovarianceLimits,
    InvalidCovarianceError,
    covariance_to_information,
    embed_2d,
    extract_2d,
    g2o_covariance_to_ros,
    g2o_to_ros_covariance,
    information_to_ros_covariance,
    ros_to_g2o_covariance,
)

RNG_SEED = 20240611


def random_spd(n: int, rng: np.random.Generator, scale: float = 0.1) -> np.ndarray:
    a = rng.normal(size=(n, n)) * scale
    return a @ a.T + np.eye(n) * scale**2


def reason_of(cov, mode="3d", limits: CovarianceLimits | None = None) -> str:
    with pytest.raises(InvalidCovarianceError) as info:
        covariance_to_information(cov, mode, limits or CovarianceLimits())
    assert isinstance(info.value, ValueError)
    return info.value.reason


# --------------------------------------------------------------------------- #
# 2D block
# --------------------------------------------------------------------------- #
def test_extract_2d_picks_rows_and_cols_0_1_5():
    cov = np.arange(36.0).reshape(6, 6)
    block = extract_2d(cov)
    expected = np.array([[0.0, 1.0, 5.0], [6.0, 7.0, 11.0], [30.0, 31.0, 35.0]])
    np.testing.assert_array_equal(block, expected)
    np.testing.assert_array_equal(extract_2d(cov.reshape(36)), expected)  # flat message layout
    assert INDICES_2D == (0, 1, 5)


def test_extract_2d_is_vectorised():
    covs = np.arange(2 * 36.0).reshape(2, 6, 6)
    out = extract_2d(covs)
    assert out.shape == (2, 3, 3)
    np.testing.assert_array_equal(out[1], extract_2d(covs[1]))


def test_embed_2d_round_trip_and_unused_axes():
    rng = np.random.default_rng(RNG_SEED)
    c3 = random_spd(3, rng)
    c6 = embed_2d(c3)
    np.testing.assert_array_equal(extract_2d(c6), c3)
    for k in (2, 3, 4):
        assert c6[k, k] == DEFAULT_UNUSED_VARIANCE
        assert np.count_nonzero(c6[k]) == 1 and np.count_nonzero(c6[:, k]) == 1
    assert embed_2d(c3, unused_variance=7.0)[3, 3] == 7.0
    np.testing.assert_allclose(np.linalg.eigvalsh(c6) > 0, True)


# --------------------------------------------------------------------------- #
# Clamping
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("unused", [0.0, 9999.0, 1e10])
def test_2d_ignores_unused_axes(unused):
    cov = np.diag([0.04, 0.09, unused, unused, unused, 0.01])
    info = covariance_to_information(cov, "2d")
    np.testing.assert_allclose(info, np.diag([25.0, 1 / 0.09, 100.0]))


def test_2d_clamps_used_axes():
    limits = CovarianceLimits(min_variance=1e-6, max_variance=1e4)
    cov = np.diag([0.0, 1e10, 1.0, 1.0, 1.0, 9999.0])
    info = covariance_to_information(cov, "2d", limits)
    np.testing.assert_allclose(info, np.diag([1e6, 1e-4, 1 / 9999.0]))


def test_3d_clamps_driver_placeholders():
    limits = CovarianceLimits(min_variance=1e-9, max_variance=1e6)
    cov = np.diag([0.01, 0.01, 0.0, 9999.0, 1e10, 0.0004])
    info = covariance_to_information(cov, "3d", limits)
    expected = np.diag([100.0, 100.0, 1e9, 4 / 9999.0, 4 / 1e6, 4 / 0.0004])
    np.testing.assert_allclose(info, expected, rtol=1e-12)


def test_clamping_preserves_correlation():
    # x/y strongly correlated, x variance above the limit: correlation is kept,
    # so the clamped matrix stays positive definite.
    limits = CovarianceLimits(min_variance=1e-9, max_variance=1.0)
    cov = np.eye(6) * 0.01
    cov[0, 0], cov[1, 1] = 100.0, 0.04
    cov[0, 1] = cov[1, 0] = 0.9 * np.sqrt(100.0 * 0.04)
    info = covariance_to_information(cov, "2d", limits)
    clamped = np.linalg.inv(info)
    assert clamped[0, 0] == pytest.approx(1.0)
    assert clamped[1, 1] == pytest.approx(0.04)
    assert clamped[0, 1] / np.sqrt(clamped[0, 0] * clamped[1, 1]) == pytest.approx(0.9)


def test_limits_validation():
    with pytest.raises(ValueError):
        CovarianceLimits(min_variance=0.0)
    with pytest.raises(ValueError):
        CovarianceLimits(min_variance=1.0, max_variance=0.5)
    with pytest.raises(ValueError):
        CovarianceLimits(max_variance=np.inf)


# --------------------------------------------------------------------------- #
# Rejections
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("mode", ["2d", "3d"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_anywhere_is_rejected(mode, bad):
    cov = np.eye(6) * 0.1
    cov[3, 4] = bad  # an element not even used in 2D
    with pytest.raises(InvalidCovarianceError) as info:
        covariance_to_information(cov, mode, field="msg.pose.covariance")
    assert info.value.reason == "non_finite"
    assert "msg.pose.covariance[22]" in str(info.value)


def test_asymmetric_is_rejected_and_names_elements():
    cov = np.eye(6) * 0.1
    cov[0, 1] = 0.05
    with pytest.raises(InvalidCovarianceError) as info:
        covariance_to_information(cov, "2d")
    assert info.value.reason == "not_symmetric"
    assert "covariance[1]" in str(info.value) and "covariance[6]" in str(info.value)


def test_small_asymmetry_is_symmetrized():
    cov = np.eye(6) * 0.1
    cov[0, 1], cov[1, 0] = 0.05, 0.05 * (1 + 1e-9)
    info = covariance_to_information(cov, "3d")
    np.testing.assert_array_equal(info, info.T)


@pytest.mark.parametrize("mode", ["2d", "3d"])
def test_indefinite_is_rejected(mode):
    cov = np.eye(6) * 0.1
    cov[0, 1] = cov[1, 0] = 0.2  # |correlation| = 2
    assert reason_of(cov, mode) == "not_positive_semidefinite"


@pytest.mark.parametrize("mode", ["2d", "3d"])
def test_singular_is_rejected(mode):
    cov = np.eye(6) * 0.1
    cov[0, 1] = cov[1, 0] = 0.1  # correlation exactly 1: semi-definite, but not invertible
    assert reason_of(cov, mode) == "singular"


def test_cross_term_on_zero_variance_axis_is_rejected():
    cov = np.eye(6) * 0.1
    cov[2, 2] = 0.0
    cov[2, 0] = cov[0, 2] = 0.01
    assert reason_of(cov, "3d") == "not_positive_semidefinite"


def test_negative_variance_is_rejected():
    cov = np.eye(6) * 0.1
    cov[5, 5] = -0.1
    assert reason_of(cov, "2d") == "negative_variance"


@pytest.mark.parametrize("mode", ["2d", "3d"])
def test_all_zero_is_detected_separately(mode):
    assert reason_of(np.zeros(36), mode) == "all_zero"


def test_2d_all_zero_block_is_all_zero():
    cov = np.zeros((6, 6))
    cov[2, 2] = cov[3, 3] = cov[4, 4] = 9999.0  # only unused axes set
    assert reason_of(cov, "2d") == "all_zero"


def test_bad_shape():
    assert reason_of(np.eye(5)) == "bad_shape"
    with pytest.raises(ValueError):
        covariance_to_information(np.eye(6), "4d")


# --------------------------------------------------------------------------- #
# 3D J scaling
# --------------------------------------------------------------------------- #
def test_3d_rotation_information_is_four_over_variance():
    s = 0.0025
    cov = np.diag([0.01, 0.02, 0.03, s, s, s])
    info = covariance_to_information(cov, "3d")
    np.testing.assert_allclose(np.diag(info)[3:], 1.0 / (s / 4.0))
    np.testing.assert_allclose(np.diag(info)[:3], [100.0, 50.0, 1 / 0.03])


def test_3d_information_is_inverse_of_j_cov_jt():
    rng = np.random.default_rng(RNG_SEED)
    cov = random_spd(6, rng)
    info = covariance_to_information(cov, "3d")
    jac = np.diag(J_DIAG)
    np.testing.assert_allclose(info @ (jac @ cov @ jac.T), np.eye(6), atol=1e-9)
    np.testing.assert_allclose(ros_to_g2o_covariance(cov), jac @ cov @ jac.T)


def test_2d_information_is_inverse_of_block():
    rng = np.random.default_rng(RNG_SEED + 1)
    cov = random_spd(6, rng)
    info = covariance_to_information(cov, "2d")
    np.testing.assert_allclose(info @ extract_2d(cov), np.eye(3), atol=1e-9)


def test_ros_g2o_round_trip_is_identity():
    rng = np.random.default_rng(RNG_SEED + 2)
    covs = np.stack([random_spd(6, rng) for _ in range(5)])
    np.testing.assert_allclose(g2o_to_ros_covariance(ros_to_g2o_covariance(covs)), covs, rtol=1e-15)
    np.testing.assert_allclose(ros_to_g2o_covariance(g2o_to_ros_covariance(covs)), covs, rtol=1e-15)


@pytest.mark.parametrize("mode", ["2d", "3d"])
def test_information_to_ros_covariance_inverts(mode):
    rng = np.random.default_rng(RNG_SEED + 3)
    cov = random_spd(6, rng)
    back = information_to_ros_covariance(covariance_to_information(cov, mode), mode)
    if mode == "3d":
        np.testing.assert_allclose(back, cov, rtol=1e-9, atol=1e-12)
    else:
        np.testing.assert_allclose(extract_2d(back), extract_2d(cov), rtol=1e-9, atol=1e-12)
        assert back[2, 2] == DEFAULT_UNUSED_VARIANCE


def test_information_to_ros_covariance_rejects_singular():
    info = np.diag([1.0, 1.0, 0.0])
    with pytest.raises(InvalidCovarianceError) as err:
        information_to_ros_covariance(info, "2d")
    assert err.value.reason == "singular"
    with pytest.raises(InvalidCovarianceError) as err:
        information_to_ros_covariance(np.full((6, 6), np.nan), "3d")
    assert err.value.reason == "non_finite"


def test_g2o_covariance_to_ros_modes():
    c3 = np.diag([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(extract_2d(g2o_covariance_to_ros(c3, "2d")), c3)
    c6 = np.diag([1.0, 1.0, 1.0, 0.25, 0.25, 0.25])
    np.testing.assert_allclose(g2o_covariance_to_ros(c6, "3d"), np.eye(6))


def _quat_vec_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    # sin(angle/2)/angle, with the limit 1/2 at 0
    factor = np.where(angle > 1e-12, np.sin(0.5 * angle) / np.where(angle > 0, angle, 1.0), 0.5)
    return factor * rotvec


def test_j_is_the_first_order_map_from_rotation_vector_to_quaternion_vector():
    """Sample ROS perturbations, map rotation vectors to quaternion vector parts,
    and compare the empirical covariance with J Cov J^T."""
    rng = np.random.default_rng(RNG_SEED + 4)
    std = np.array([0.05, 0.08, 0.02, 0.01, 0.015, 0.02])
    corr = np.eye(6)
    corr[0, 5] = corr[5, 0] = 0.6
    corr[3, 4] = corr[4, 3] = -0.4
    corr[1, 3] = corr[3, 1] = 0.3
    cov_ros = corr * std[:, None] * std[None, :]
    samples = rng.multivariate_normal(np.zeros(6), cov_ros, size=400_000)
    mapped = np.concatenate([samples[:, :3], _quat_vec_from_rotvec(samples[:, 3:])], axis=1)
    empirical = np.cov(mapped, rowvar=False)
    predicted = ros_to_g2o_covariance(cov_ros)
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    assert np.max(np.abs(empirical - predicted) / scale) < 0.01
    # Without J the rotation block would be off by a factor of four.
    assert np.allclose(np.diag(empirical)[3:] / np.diag(cov_ros)[3:], 0.25, rtol=0.02)
