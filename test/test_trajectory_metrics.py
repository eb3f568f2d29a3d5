"""ATE / RPE after SE(2)/SE(3) alignment (graph_slam_backend.eval.trajectory_metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.eval.trajectory_metrics import (
    absolute_trajectory_error,
    align_trajectory,
    apply_alignment,
    interpolate_reference,
    relative_pose_error,
    umeyama_alignment,
)
from graph_slam_backend.geometry import se2, se3


def _trajectory(dim: int, n: int = 60, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if dim == 2:
        steps = np.column_stack([rng.uniform(0.2, 1.0, n), rng.normal(0, 0.1, n),
                                 rng.normal(0, 0.3, n)])
        out = np.zeros((n, 3))
        for k in range(1, n):
            out[k] = se2.compose(out[k - 1], steps[k])
        return out
    steps = np.concatenate([rng.normal(0, 0.5, (n, 3)),
                            se3.from_rotation_vector(rng.normal(0, 0.3, (n, 3)))], 1)
    out = np.zeros((n, 7))
    out[0, 6] = 1.0
    for k in range(1, n):
        out[k] = se3.compose(out[k - 1], steps[k])
    return out


def _random_transform(dim: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if dim == 2:
        return np.array([rng.normal() * 20, rng.normal() * 20, rng.uniform(-np.pi, np.pi)])
    return np.concatenate([rng.normal(size=3) * 20, se3.from_rotation_vector(rng.normal(size=3))])


def _move(poses: np.ndarray, t: np.ndarray) -> np.ndarray:
    lie = se2 if poses.shape[1] == 3 else se3
    return lie.compose(np.broadcast_to(t, poses.shape), poses)


@pytest.mark.parametrize("dim", [2, 3])
def test_rigidly_moved_trajectory_has_zero_ate(dim):
    ref = _trajectory(dim)
    est = _move(ref, _random_transform(dim))
    ate = absolute_trajectory_error(est, ref)
    assert ate.rmse < 1e-9 and ate.translation.max < 1e-9
    assert ate.rotation.max < 1e-9
    assert absolute_trajectory_error(est, ref, align=False).rmse > 1.0


@pytest.mark.parametrize("dim", [2, 3])
def test_alignment_recovers_the_transform(dim):
    ref = _trajectory(dim, seed=5)
    t = _random_transform(dim, seed=7)
    est = _move(ref, t)
    aligned, alignment = align_trajectory(est, ref)
    assert np.allclose(aligned[:, :dim], ref[:, :dim], atol=1e-9)
    lie = se2 if dim == 2 else se3
    recovered = alignment.as_pose()
    identity = lie.compose(recovered, t)  # the alignment undoes t
    assert np.allclose(identity[:dim], 0.0, atol=1e-9)
    if dim == 2:
        assert abs(se2.wrap_angle(identity[2])) < 1e-9
    else:
        assert abs(abs(identity[6]) - 1.0) < 1e-9


def test_known_offset_gives_known_rmse():
    """Planar points, each twice with +d and -d along z: no rigid motion can absorb it."""
    rng = np.random.default_rng(2)
    xy = rng.normal(size=(40, 2)) * 5
    ref = np.zeros((80, 7))
    ref[:, :2] = np.repeat(xy, 2, axis=0)
    ref[:, 6] = 1.0
    d = 0.3
    est = ref.copy()
    est[:, 2] = np.tile([d, -d], 40)
    est = _move(est, _random_transform(3, seed=9))
    ate = absolute_trajectory_error(est, ref)
    assert ate.rmse == pytest.approx(d, abs=1e-9)
    assert np.allclose(ate.errors, d, atol=1e-9)


def test_constant_offset_without_alignment():
    ref = _trajectory(2)
    est = ref.copy()
    est[:, :2] += (0.3, 0.4)
    assert absolute_trajectory_error(est, ref, align=False).rmse == pytest.approx(0.5)
    assert absolute_trajectory_error(est, ref).rmse < 1e-9


def test_umeyama_with_scale_and_proper_rotation():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(30, 3))
    rot = se3.quat_to_matrix(se3.from_rotation_vector(np.array([0.3, -1.0, 2.0])))
    y = 2.5 * x @ rot.T + np.array([1.0, 2.0, 3.0])
    a = umeyama_alignment(x, y, with_scale=True)
    assert a.scale == pytest.approx(2.5)
    assert np.allclose(a.rotation, rot) and np.allclose(a.translation, [1, 2, 3])
    mirrored = x * np.array([1.0, 1.0, -1.0])  # a reflection is never returned
    r = umeyama_alignment(x, mirrored).rotation
    assert np.linalg.det(r) == pytest.approx(1.0)
    collinear = np.outer(np.arange(5.0), [1.0, 2.0, 0.0])
    assert np.linalg.det(umeyama_alignment(collinear, collinear + 1).rotation) == \
        pytest.approx(1.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_rpe_of_a_constant_step_error(dim):
    ref = _trajectory(dim, seed=3)
    lie = se2 if dim == 2 else se3
    delta = np.array([0.03, -0.04, 0.01]) if dim == 2 else np.concatenate(
        [[0.03, -0.04, 0.0], se3.from_rotation_vector(np.array([0.0, 0.0, 0.01]))])
    steps = lie.between(ref[:-1], ref[1:])
    est = np.empty_like(ref)
    est[0] = ref[0]
    for k in range(len(steps)):
        est[k + 1] = lie.compose(est[k], lie.compose(steps[k], delta))
    rpe = relative_pose_error(_move(est, _random_transform(dim)), ref)
    assert rpe.translation.rmse == pytest.approx(0.05, abs=1e-9)
    assert rpe.rotation.rmse == pytest.approx(0.01, abs=1e-9)
    assert relative_pose_error(_move(ref, _random_transform(dim)), ref).translation.max < 1e-9


def test_apply_alignment_keeps_quaternions_unit():
    est = _trajectory(3)
    _, a = align_trajectory(est, _move(est, _random_transform(3)))
    moved = apply_alignment(est, a)
    assert np.allclose(np.linalg.norm(moved[:, 3:], axis=1), 1.0)


def test_interpolate_reference():
    stamps = np.array([10, 20, 40], dtype=np.int64)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.5], [3.0, 2.0, 1.5]])
    mask, got = interpolate_reference(np.array([5, 10, 15, 30, 40, 50]), stamps, poses)
    assert mask.tolist() == [False, True, True, True, True, False]
    assert np.allclose(got, [[0, 0, 0], [0.5, 0, 0.25], [2.0, 1.0, 1.0], [3, 2, 1.5]])


def test_shape_errors():
    with pytest.raises(ValueError):
        absolute_trajectory_error(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        absolute_trajectory_error(np.zeros((3, 4)), np.zeros((3, 4)))
    with pytest.raises(ValueError):
        relative_pose_error(np.zeros((3, 3)), np.zeros((3, 3)), delta=0)
