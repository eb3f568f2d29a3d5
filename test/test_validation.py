"""The validators of graph_slam_backend.validation: per-message and batch paths side by side.

Poses: :func:`check_pose7` (per message, plain floats) against :func:`check_pose7_batch` /
:func:`pose7_row_reasons` (vectorised) and ``msg_adapters.validate_pose7``.  Covariances:
:func:`covariance_problem` (reference) against :func:`covariance_problem_3x3` (fast 2D path)
and against :func:`covariance_to_information`, which uses the same validator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import msg_adapters as ma
from graph_slam_backend.noise.information import (
    InvalidCovarianceError,
    covariance_to_information,
    embed_2d,
)
from graph_slam_backend.validation.covariance import (
    PSD_TOLERANCE,
    SYMMETRY_RTOL,
    covariance_block,
    covariance_problem,
    covariance_problem_3x3,
)
from graph_slam_backend.validation.pose import (
    QUATERNION_NORM_TOLERANCE,
    check_pose7,
    check_pose7_batch,
    pose7_row_reasons,
)
from graph_slam_backend.validation.reasons import Reason

MAX_T = 1.0e6
TINY = float(np.finfo(np.float64).tiny)
DENORMAL = 5e-324
TOL = QUATERNION_NORM_TOLERANCE
IDENTITY = [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]


# ----------------------------------------------------------------------------- poses
def _with(index: int, value: float) -> list[float]:
    p = list(IDENTITY)
    p[index] = value
    return p


def _q(*q: float) -> list[float]:
    return IDENTITY[:3] + list(q)


def _unit_scaled(scale: float) -> list[float]:
    return _q(*(0.5 * scale,) * 4)


POSES = [
    # id, pose, reason (None: accepted)
    ("identity", IDENTITY, None),
    ("negative_w", _q(0.0, 0.0, 0.0, -1.0), None),
    ("near_unit", _q(*(np.array([0.1, -0.2, 0.3, -0.9]) * 1.005 / math.sqrt(0.95))), None),
    ("translation_at_limit", [MAX_T, -MAX_T, MAX_T, 0.0, 0.0, 0.0, 1.0], None),
    ("norm_just_inside_high", _unit_scaled(1.0 + TOL - 1e-9), None),
    ("norm_just_inside_low", _unit_scaled(1.0 - TOL + 1e-9), None),
    ("smallest_normal_norm_is_not_zero_but_off", _q(TINY, 0.0, 0.0, 0.0), "non_unit_quaternion"),
    *[(f"nan_slot_{k}", _with(k, math.nan), "non_finite") for k in range(7)],
    *[(f"inf_slot_{k}", _with(k, math.inf), "non_finite") for k in range(7)],
    *[(f"minus_inf_slot_{k}", _with(k, -math.inf), "non_finite") for k in range(7)],
    ("nan_beats_huge_translation", [1e300, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0], "non_finite"),
    *[(f"translation_above_limit_{k}", _with(k, math.nextafter(MAX_T, math.inf)),
       "translation_too_large") for k in range(3)],
    ("translation_minus_1e300", _with(1, -1e300), "translation_too_large"),
    ("translation_beats_zero_quaternion", [2e6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
     "translation_too_large"),
    ("zero_quaternion", _q(0.0, 0.0, 0.0, 0.0), "zero_quaternion"),
    ("negative_zero_quaternion", _q(-0.0, -0.0, -0.0, -0.0), "zero_quaternion"),
    ("denormal_quaternion", _q(DENORMAL, 0.0, 0.0, DENORMAL), "zero_quaternion"),
    ("denormal_1e-310", _q(1e-310, 0.0, 0.0, 1e-310), "zero_quaternion"),
    ("just_below_smallest_normal", _q(math.nextafter(TINY, 0.0), 0.0, 0.0, 0.0),
     "zero_quaternion"),
    ("tiny_but_normal_norm_1e-200", _q(1e-200, 0.0, 0.0, 0.0), "non_unit_quaternion"),
    ("huge_norm_1e200", _q(1e200, 0.0, 0.0, 1e200), "non_unit_quaternion"),
    ("norm_overflows", _q(1.7e308, 1.7e308, 1.7e308, 1.7e308), "non_unit_quaternion"),
    ("norm_2", _q(0.0, 0.0, 0.0, 2.0), "non_unit_quaternion"),
    ("norm_half", _q(0.0, 0.0, 0.0, 0.5), "non_unit_quaternion"),
    ("w_1.01_off_by_a_hair_more_than_tol", _q(0.0, 0.0, 0.0, 1.01), "non_unit_quaternion"),
    ("norm_just_outside_high", _unit_scaled(1.0 + TOL + 1e-9), "non_unit_quaternion"),
    ("norm_just_outside_low", _unit_scaled(1.0 - TOL - 1e-9), "non_unit_quaternion"),
]

MALFORMED = [
    ("empty", [], "bad_shape"),
    ("six_values", [0.0] * 6, "bad_shape"),
    ("eight_values", [0.0] * 8, "bad_shape"),
    ("fourteen_values", IDENTITY * 2, "bad_shape"),
    ("scalar", 1.0, "bad_shape"),
    ("strings", ["a"] * 7, "not_numeric"),
    ("ragged", [[1.0, 2.0], [3.0]], "not_numeric"),
    ("object", object(), "not_numeric"),
]


def _ids(cases):
    return [c[0] for c in cases]


def _reason(detail: str) -> str | None:
    return detail or None


@pytest.mark.parametrize(("case", "pose", "reason"), POSES, ids=_ids(POSES))
def test_pose_per_message_and_batch_agree(case, pose, reason):
    values, detail, message = check_pose7(pose, MAX_T)
    assert _reason(detail) == reason
    assert (values is None) == (reason is not None) and bool(message) == (reason is not None)
    for given in (pose, [pose], np.array([pose, pose])):
        out, index, batch_detail, batch_message = check_pose7_batch(given, MAX_T)
        assert _reason(batch_detail) == reason, given
        assert index == (None if reason is None else 0)
        assert batch_message == message
    if reason is None:
        q = np.asarray(pose[3:])
        np.testing.assert_allclose(check_pose7_batch(pose, MAX_T)[0][3:], q / np.linalg.norm(q),
                                   rtol=0, atol=1e-15)
        assert values == pose  # the per-message form leaves normalizing to the caller


@pytest.mark.parametrize(("case", "pose", "reason"), MALFORMED, ids=_ids(MALFORMED))
def test_malformed_pose_per_message_and_batch_agree(case, pose, reason):
    values, detail, _ = check_pose7(pose, MAX_T)
    assert (values, detail) == (None, reason)
    out, index, batch_detail, _ = check_pose7_batch(pose if case != "six_values" else [pose])
    assert (out, index, batch_detail) == (None, None, reason)


def test_pose_reasons_are_members_of_the_enumeration():
    for _, pose, reason in POSES + MALFORMED:
        detail = check_pose7(pose, MAX_T)[1]
        assert detail == (reason or "") and (detail == "" or isinstance(detail, Reason))


def test_pose_row_reasons_over_the_whole_catalogue_at_once():
    batch = np.array([pose for _, pose, _ in POSES])
    expected = [_reason(check_pose7(p, MAX_T)[1]) for p in batch]
    assert pose7_row_reasons(batch, MAX_T) == expected == [r for _, _, r in POSES]
    first_bad = next(k for k, r in enumerate(expected) if r is not None)
    _, index, detail, _ = check_pose7_batch(batch, MAX_T)
    assert (index, detail) == (first_bad, expected[first_bad])
    rng = np.random.default_rng(7)
    order = rng.permutation(len(batch))
    assert pose7_row_reasons(batch[order], MAX_T) == [expected[k] for k in order]


@pytest.mark.parametrize("tolerance", [1e-6, 0.1])
def test_pose_tolerance_and_limit_are_passed_through(tolerance):
    poses = np.array([_unit_scaled(1.0 + 0.5 * tolerance), _unit_scaled(1.0 + 2.0 * tolerance),
                      _with(0, 50.0)])
    per = [_reason(check_pose7(p, 10.0, tolerance)[1]) for p in poses]
    assert per == [None, "non_unit_quaternion", "translation_too_large"]
    assert pose7_row_reasons(poses, 10.0, tolerance) == per


def test_msg_adapters_validate_pose7_uses_the_same_reasons():
    batch = np.array([IDENTITY, IDENTITY, _q(0.0, 0.0, 0.0, 0.0)])
    with pytest.raises(ma.InvalidPoseError) as err:
        ma.validate_pose7(batch, field="path.poses")
    assert err.value.reason is Reason.ZERO_QUATERNION and err.value.index == 2
    assert str(err.value).startswith("path.poses[2] ")
    limits = ma.PoseLimits(max_translation=MAX_T)
    for _, pose, reason in POSES:
        if reason is None:
            np.testing.assert_allclose(ma.validate_pose7(pose, limits),
                                       check_pose7_batch(pose, MAX_T)[0])
            continue
        with pytest.raises(ma.InvalidPoseError) as err:
            ma.validate_pose7(pose, limits, field="msg.pose")
        assert err.value.reason == reason and err.value.index is None
        assert str(err.value).startswith("msg.pose ")
    with pytest.raises(ma.InvalidPoseError) as err:
        ma.validate_pose7(["a"] * 7)
    assert err.value.reason == "not_numeric" and isinstance(err.value, ValueError)


# ----------------------------------------------------------------------------- covariances
S = np.sqrt([0.04, 0.09, 0.01])  # standard deviations of the base block


def _block(*, d=(0.04, 0.09, 0.01), r=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A symmetric 3x3 from variances and correlations (r01, r02, r12)."""
    s = np.sqrt(np.abs(d))
    m = np.diag(np.asarray(d, dtype=float))
    for (i, j), rij in zip(((0, 1), (0, 2), (1, 2)), r, strict=True):
        m[i, j] = m[j, i] = rij * s[i] * s[j]
    return m


def _set(m: np.ndarray, *entries) -> np.ndarray:
    m = m.copy()
    for (i, j), v in entries:
        m[i, j] = v
    return m


BASE = _block(r=(0.3, -0.2, 0.1))
_TOL01 = SYMMETRY_RTOL * (S[0] * S[1])  # the symmetry tolerance of element (0, 1)

COVARIANCES = [
    # id, 3x3 block, reason (None: a usable, possibly singular, covariance)
    ("valid", BASE, None),
    ("diagonal", _block(), None),
    *[(f"nan_at_{i}{j}", _set(BASE, ((i, j), np.nan)), "non_finite")
      for i in range(3) for j in range(3)],
    ("inf_variance", _set(BASE, ((2, 2), np.inf)), "non_finite"),
    ("minus_inf_cross_term", _set(BASE, ((1, 2), -np.inf)), "non_finite"),
    ("all_zero", np.zeros((3, 3)), "all_zero"),
    ("all_negative_zero", np.full((3, 3), -0.0), "all_zero"),
    ("negative_variance", _set(BASE, ((2, 2), -1.0)), "negative_variance"),
    ("slightly_negative_variance", _set(BASE, ((0, 0), -1e-300)), "negative_variance"),
    ("negative_variance_beats_asymmetry", _set(BASE, ((1, 1), -1.0), ((0, 1), 5.0)),
     "negative_variance"),
    ("asymmetric", _set(BASE, ((0, 1), 0.0)), "not_symmetric"),
    ("asymmetry_just_inside_tolerance", _set(BASE, ((1, 0), BASE[0, 1] + 0.999 * _TOL01)), None),
    ("asymmetry_just_outside_tolerance", _set(BASE, ((1, 0), BASE[0, 1] + 1.001 * _TOL01)),
     "not_symmetric"),
    ("asymmetry_beats_indefinite", _set(_block(r=(2.0, 0, 0)), ((0, 1), 0.0)), "not_symmetric"),
    ("zero_variance_axis", _block(d=(0.04, 0.0, 0.01), r=(0.0, 0.5, 0.0)), None),
    ("two_zero_variance_axes", _block(d=(0.0, 0.0, 0.01)), None),
    ("zero_variance_with_cross_term", _set(_block(d=(0.04, 0.0, 0.01)), ((0, 1), 1e-3),
                                           ((1, 0), 1e-3)), "not_positive_semidefinite"),
    ("zero_variance_with_tiny_cross_term", _set(_block(d=(0.04, 0.0, 0.01)), ((2, 1), 1e-300),
                                                ((1, 2), 1e-300)), "not_positive_semidefinite"),
    ("zero_variances_cross_term_between_them", _set(_block(d=(0.0, 0.0, 0.01)), ((0, 1), 1e-3),
                                                    ((1, 0), 1e-3)),
     "not_positive_semidefinite"),
    ("zero_variance_asymmetric_cross_term", _set(_block(d=(0.04, 0.0, 0.01)), ((0, 1), 1e-3)),
     "not_symmetric"),
    ("singular_correlation_one", _block(r=(1.0, 0.0, 0.0)), None),
    ("singular_correlation_minus_one", _block(r=(0.0, -1.0, 0.0)), None),
    ("singular_rank_one", np.outer(S, S), None),
    ("singular_det_zero", _block(r=(-0.5, -0.5, -0.5)), None),
    ("within_psd_tolerance", _block(r=(1.0 + 1e-12, 0.0, 0.0)), None),
    ("slightly_indefinite_2x2", _block(r=(1.0 + 1e-6, 0.0, 0.0)), "not_positive_semidefinite"),
    ("slightly_indefinite_det", _block(r=(-0.5 - 1e-6, -0.5 - 1e-6, -0.5 - 1e-6)),
     "not_positive_semidefinite"),
    ("det_within_tolerance", _block(r=(-0.5 - 1e-13, -0.5 - 1e-13, -0.5 - 1e-13)), None),
    ("indefinite", _block(r=(0.9, 0.9, -0.9)), "not_positive_semidefinite"),
    ("correlation_two", _block(r=(0.0, 2.0, 0.0)), "not_positive_semidefinite"),
    ("huge_variances", _block(d=(1e300, 1e300, 1e300), r=(0.5, 0.2, 0.1)), None),
    ("mixed_scales", _block(d=(1e300, 1e-300, 1.0), r=(0.5, 0.2, 0.1)), None),
    ("mixed_scales_slightly_indefinite", _block(d=(1e6, 1e-6, 1.0), r=(0.0, 0.0, 1.0 + 1e-6)),
     "not_positive_semidefinite"),
    ("huge_cross_term", _set(_block(d=(1.0, 1.0, 1.0)), ((0, 1), 1e300), ((1, 0), 1e300)),
     "not_positive_semidefinite"),
    ("correlation_overflows", _set(_block(d=(1e-300, 1e-300, 1.0)), ((0, 1), 1e300),
                                   ((1, 0), 1e300)), "not_positive_semidefinite"),
    ("denormal_variance", _block(d=(DENORMAL, 1.0, 1.0)), None),
    ("denormal_variances_correlated", _block(d=(DENORMAL, DENORMAL, 1.0), r=(0.5, 0.0, 0.0)),
     None),
]


@pytest.mark.parametrize(("case", "block", "reason"), COVARIANCES, ids=_ids(COVARIANCES))
def test_covariance_reference_and_fast_path_agree(case, block, reason):
    assert covariance_problem(block) == reason
    assert covariance_problem_3x3(block.tolist()) == reason
    if reason is not None:
        assert isinstance(covariance_problem(block), Reason)


@pytest.mark.parametrize(("case", "block", "reason"), COVARIANCES, ids=_ids(COVARIANCES))
def test_covariance_reference_on_6x6_embedding_agrees(case, block, reason):
    """Unit variances on three more axes change no verdict but the all-zero one."""
    if reason == "all_zero":
        return
    big = np.eye(6)
    big[:3, :3] = block
    assert covariance_problem(big) == reason


@pytest.mark.parametrize("rtol", [0.0, 1e-3])
def test_symmetry_tolerance_is_a_parameter_of_both_paths(rtol):
    m = _set(BASE, ((1, 0), BASE[0, 1] * (1 + 1e-4)))
    expected = None if rtol else "not_symmetric"
    assert covariance_problem(m, symmetry_rtol=rtol) == expected
    assert covariance_problem_3x3(m.tolist(), symmetry_rtol=rtol) == expected


@pytest.mark.parametrize("axis", [(0, 0), (2, 2), (3, 4), (5, 5), (4, 1)])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_on_used_and_unused_axes(axis, bad):
    cov6 = embed_2d(BASE)
    cov6[axis] = bad
    block = covariance_block(cov6, 2)
    assert covariance_problem(block) == covariance_problem_3x3(block.tolist()) == "non_finite"
    assert covariance_problem(covariance_block(cov6, 3)) == "non_finite"
    for mode in ("2d", "3d"):
        with pytest.raises(InvalidCovarianceError) as err:
            covariance_to_information(cov6, mode)
        assert err.value.reason is Reason.NON_FINITE


def test_huge_unused_variances_do_not_look_non_finite():
    cov6 = embed_2d(BASE, unused_variance=1.7e308)  # their sum overflows
    block = covariance_block(cov6, 2)
    np.testing.assert_array_equal(block, BASE)
    assert covariance_problem_3x3(block.tolist()) is None


def test_covariance_block_shapes():
    assert covariance_block(np.zeros(35), 2) is None
    assert covariance_block(["a"] * 36, 3) is None
    assert covariance_block(np.zeros((6, 6)), 3).shape == (6, 6)


@pytest.mark.parametrize(("case", "block", "reason"), COVARIANCES, ids=_ids(COVARIANCES))
def test_covariance_to_information_uses_the_validator(case, block, reason):
    """2D: the validator's reason; a usable covariance is inverted unless singular."""
    cov6 = embed_2d(block)
    try:
        info = covariance_to_information(cov6, "2d")
    except InvalidCovarianceError as exc:
        assert isinstance(exc.reason, Reason)
        assert exc.reason == (reason or "singular"), str(exc)
        return
    assert reason is None
    assert np.isfinite(info).all() and np.linalg.eigvalsh(info).min() > 0.0


def test_psd_tolerance_is_in_correlation_units():
    # The same correlation structure at any scale gets the same verdict.
    r = (-0.5 - 0.1 * PSD_TOLERANCE, -0.5, -0.5)
    for scale in (1e-200, 1.0, 1e200):
        m = _block(d=(scale, scale, scale), r=r)
        assert covariance_problem(m) is None and covariance_problem_3x3(m.tolist()) is None
