"""SE(2) and SE(3) batch functions: group laws, adjoints, interpolation and conversions."""

import numpy as np
import pytest
from scipy.linalg import expm

from graph_slam_backend.geometry import group, pose7_to_pose, pose_to_pose7, se2, se3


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


# ----------------------------------------------------------------------------- group(dim)
def test_group_returns_the_module_of_a_dimension():
    assert group(2) is se2 and group(3) is se3
    for dim in (2, 3):
        g = group(dim)
        assert (g.DIM, g.POSE_SIZE, g.TANGENT_SIZE) == (dim, *{2: (3, 3), 3: (7, 6)}[dim])


@pytest.mark.parametrize("dim", [0, 1, 4, "2", 2.5, None])
def test_group_refuses_other_dimensions(dim):
    with pytest.raises(ValueError, match="dimension must be 2 or 3"):
        group(dim)


# ----------------------------------------------------------------------------- adjoint
def _hat(eps: np.ndarray) -> np.ndarray:
    """Lie algebra matrix of a tangent vector (translation first, rotation vector)."""
    if eps.shape[-1] == 3:
        (vx, vy, w) = eps
        return np.array([[0.0, -w, vx], [w, 0.0, vy], [0.0, 0.0, 0.0]])
    out = np.zeros((4, 4))
    out[:3, :3] = se3.skew(eps[3:])
    out[:3, 3] = eps[:3]
    return out


def _exp(eps: np.ndarray) -> np.ndarray:
    return expm(_hat(eps))


ADJOINT_POSES = {
    2: [
        ("identity", [0.0, 0.0, 0.0]),
        ("near_identity", [1e-9, -2e-9, 1e-9]),
        ("general", [2.0, -1.5, 0.7]),
        ("near_pi", [0.5, 3.0, np.pi - 1e-9]),
        ("minus_pi", [-4.0, 1.0, -np.pi]),
    ],
    3: [
        ("identity", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
        ("near_identity", np.concatenate([[1e-9, 0.0, -1e-9],
                                          se3.from_rotation_vector(np.array([1e-9, 0, 2e-9]))])),
        ("general", np.concatenate([[2.0, -1.5, 0.3],
                                    se3.from_rotation_vector(np.array([0.3, -0.5, 0.8]))])),
        ("near_pi", np.concatenate([[0.5, 3.0, -1.0], se3.from_rotation_vector(
            (np.pi - 1e-7) * np.array([0.0, 0.6, 0.8]))])),
        ("pi_about_x", [1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0]),
    ],
}
ADJOINT_CASES = [(dim, name, np.asarray(pose, float))
                 for dim, poses in ADJOINT_POSES.items() for name, pose in poses]


@pytest.mark.parametrize(("dim", "name", "pose"), ADJOINT_CASES,
                         ids=[f"{d}d-{n}" for d, n, _ in ADJOINT_CASES])
@pytest.mark.parametrize("size", [1e-6, 0.3])
def test_adjoint_moves_a_perturbation_across_the_pose(dim, name, pose, size):
    """``T Exp(eps) = Exp(Ad(T) eps) T`` with the exact exponential (matrix exponential)."""
    g = group(dim)
    rng = np.random.default_rng(11)
    t = g.to_matrix(pose)
    for _ in range(5):
        eps = rng.normal(size=g.TANGENT_SIZE) * size
        left = t @ _exp(eps)
        right = _exp(g.adjoint(pose) @ eps) @ t
        np.testing.assert_allclose(left, right, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_adjoint_first_order_with_the_group_functions(dim):
    """With the package's own compose: ``T * d(eps)`` and ``d(Ad eps) * T`` agree to O(eps^2)."""
    g = group(dim)
    rng = np.random.default_rng(12)
    poses = random_se2(rng, 20) if dim == 2 else random_se3(rng, 20)
    eps = rng.normal(size=(20, g.TANGENT_SIZE)) * 1e-7

    def small(e):  # Exp to first order, as a pose
        if dim == 2:
            return e
        return np.concatenate([e[..., :3], se3.from_rotation_vector(e[..., 3:])], -1)

    moved = np.einsum("nij,nj->ni", g.adjoint(poses), eps)
    left = g.compose(poses, small(eps))
    right = g.compose(small(moved), poses)
    np.testing.assert_allclose(g.to_matrix(left), g.to_matrix(right), rtol=0, atol=1e-12)
    assert g.adjoint(poses).shape == (20, g.TANGENT_SIZE, g.TANGENT_SIZE)


@pytest.mark.parametrize("dim", [2, 3])
def test_adjoint_of_inverse_is_inverse_of_adjoint(dim):
    g = group(dim)
    rng = np.random.default_rng(13)
    poses = random_se2(rng, 10) if dim == 2 else random_se3(rng, 10)
    product = g.adjoint(g.inverse(poses)) @ g.adjoint(poses)
    np.testing.assert_allclose(product, np.broadcast_to(np.eye(g.TANGENT_SIZE), product.shape),
                               atol=1e-12)


# ----------------------------------------------------------------------------- tangent_rotation
def test_tangent_rotation_se2():
    rng = np.random.default_rng(14)
    poses = random_se2(rng, 10)
    rot = se2.tangent_rotation(poses)
    np.testing.assert_allclose(rot[:, :2, :2], se2.rotation_matrix(poses[:, 2]))
    np.testing.assert_array_equal(rot[:, 2], np.tile([0.0, 0.0, 1.0], (10, 1)))
    np.testing.assert_array_equal(rot[:, :2, 2], 0.0)
    # a pose without translation: the adjoint is the tangent rotation
    pure = poses.copy()
    pure[:, :2] = 0.0
    np.testing.assert_allclose(se2.adjoint(pure), se2.tangent_rotation(pure), atol=1e-15)


def test_tangent_rotation_se3():
    rng = np.random.default_rng(15)
    poses = random_se3(rng, 10)
    rot = se3.tangent_rotation(poses)
    r = se3.quat_to_matrix(poses[:, 3:])
    np.testing.assert_allclose(rot[:, :3, :3], r)
    np.testing.assert_allclose(rot[:, 3:, 3:], r)
    np.testing.assert_array_equal(rot[:, :3, 3:], 0.0)
    np.testing.assert_array_equal(rot[:, 3:, :3], 0.0)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(6), rot.shape),
                               atol=1e-12)
    # Ad(T) = [[I, [t]x], [0, I]] diag(R, R)
    shear = np.broadcast_to(np.eye(6), (10, 6, 6)).copy()
    shear[:, :3, 3:] = se3.skew(poses[:, :3])
    np.testing.assert_allclose(se3.adjoint(poses), shear @ rot, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_tangent_rotation_expresses_a_body_vector_in_parent_axes(dim):
    """A body-frame translation step, rotated to parent axes, is the parent-frame step."""
    g = group(dim)
    pose = np.array([1.0, 2.0, 0.8]) if dim == 2 else np.concatenate(
        [[1.0, 2.0, 3.0], se3.from_rotation_vector(np.array([0.2, -0.4, 0.8]))])
    step = np.zeros(g.TANGENT_SIZE)
    step[:2] = [0.3, -0.1]
    body = g.compose(pose, g.retract(g.identity(), step))
    parent_step = g.tangent_rotation(pose) @ step
    np.testing.assert_allclose(body[:dim] - pose[:dim], parent_step[:dim], atol=1e-12)


# ----------------------------------------------------------------------------- interpolate
def test_interpolate_se2_ends_and_shorter_way_round():
    a = np.array([1.0, 2.0, 3.0])
    b = np.array([3.0, -2.0, -3.0])
    np.testing.assert_array_equal(se2.interpolate(a, b, 0.0), a)  # exact
    end = se2.interpolate(a, b, 1.0)
    np.testing.assert_allclose(end[:2], b[:2], atol=1e-15)
    assert np.isclose(se2.wrap_angle(end[2] - b[2]), 0.0, atol=1e-12)
    mid = se2.interpolate(a, b, 0.5)
    np.testing.assert_allclose(mid[:2], [2.0, 0.0])
    # 3 -> -3 rad goes through pi (0.28 rad), not through 0 (6 rad)
    assert abs(se2.wrap_angle(mid[2] - np.pi)) < 1e-12
    assert -np.pi <= mid[2] < np.pi
    quarter = se2.interpolate(a, b, 0.25)
    assert np.isclose(se2.wrap_angle(quarter[2] - 3.0), 0.25 * (2 * np.pi - 6.0))


def test_interpolate_se2_batch():
    rng = np.random.default_rng(16)
    a, b = random_se2(rng, 8), random_se2(rng, 8)
    s = np.linspace(0.0, 1.0, 8)
    out = se2.interpolate(a, b, s)
    assert out.shape == (8, 3)
    np.testing.assert_array_equal(out[0], a[0])
    for k in range(8):
        np.testing.assert_allclose(out[k], se2.interpolate(a[k], b[k], s[k]))


def _angle_between(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(q0 * q1, -1)), 0.0, 1.0))


def test_interpolate_se3_ends_and_slerp():
    a = np.concatenate([[1.0, 2.0, 3.0], se3.from_rotation_vector(np.array([0.0, 0.0, 0.2]))])
    b = np.concatenate([[3.0, 0.0, -1.0], se3.from_rotation_vector(np.array([0.0, 0.0, 2.2]))])
    np.testing.assert_array_equal(se3.interpolate(a, b, 0.0), a)  # exact
    same_se3(se3.interpolate(a, b, 1.0), b)
    for s in (0.25, 0.5, 0.9):
        out = se3.interpolate(a, b, s)
        np.testing.assert_allclose(out[:3], a[:3] + s * (b[:3] - a[:3]))
        assert np.isclose(np.linalg.norm(out[3:]), 1.0)
        # constant angular rate about the common axis: rotation 0.2 + 2 s about z
        same_se3(out, np.concatenate([out[:3], se3.from_rotation_vector(
            np.array([0.0, 0.0, 0.2 + 2.0 * s]))]), 1e-12)
    # -q is the same rotation: the result does not depend on the sign
    flipped = b.copy()
    flipped[3:] *= -1.0
    same_se3(se3.interpolate(a, flipped, 0.5), se3.interpolate(a, b, 0.5))


def test_slerp_shorter_arc_and_nearly_equal_quaternions():
    q0 = se3.from_rotation_vector(np.array([0.0, 0.0, 3.0]))
    q1 = se3.from_rotation_vector(np.array([0.0, 0.0, -3.0]))  # 0.28 rad apart the short way
    mid = se3.slerp(q0, q1, 0.5)
    assert _angle_between(mid, q0) == pytest.approx(0.5 * (2 * np.pi - 6.0), abs=1e-9)
    np.testing.assert_allclose(se3.to_rotation_vector(se3.canonical_quat(mid))[:2], 0.0,
                               atol=1e-12)
    q2 = se3.normalize_quat(q0 + np.array([1e-12, 0.0, 0.0, 0.0]))
    out = se3.slerp(q0, q2, 0.5)
    assert np.isfinite(out).all() and np.isclose(np.linalg.norm(out), 1.0)
    rng = np.random.default_rng(17)
    qa, qb = se3.normalize_quat(rng.normal(size=(20, 4))), se3.normalize_quat(rng.normal(
        size=(20, 4)))
    s = rng.uniform(size=20)
    out = se3.slerp(qa, qb, s)
    np.testing.assert_allclose(_angle_between(qa, out), s * _angle_between(qa, qb), atol=1e-9)


# ----------------------------------------------------------------------------- pose7
def test_pose7_round_trips_se2():
    rng = np.random.default_rng(18)
    poses = random_se2(rng, 30)
    back = se2.from_pose7(se2.to_pose7(poses))
    np.testing.assert_allclose(back[:, :2], poses[:, :2])
    np.testing.assert_allclose(se2.wrap_angle(back[:, 2] - poses[:, 2]), 0.0, atol=1e-12)
    p7 = se2.to_pose7(poses)
    assert p7.shape == (30, 7)
    np.testing.assert_array_equal(p7[:, 2:5], 0.0)
    np.testing.assert_allclose(np.linalg.norm(p7[:, 3:], axis=1), 1.0)
    # a near-unit quaternion is normalized; z, roll and pitch are dropped
    scaled = p7.copy()
    scaled[:, 3:] *= 1.005
    scaled[:, 2] = 7.0
    np.testing.assert_allclose(se2.from_pose7(scaled), back, atol=1e-12)
    assert se2.from_pose7(se2.to_pose7(np.array([0.0, 0.0, -np.pi])))[2] == pytest.approx(-np.pi)


def test_pose7_round_trips_se3():
    rng = np.random.default_rng(19)
    poses = random_se3(rng, 30)
    p7 = se3.to_pose7(poses)
    np.testing.assert_array_equal(p7, poses)
    assert p7 is not poses and not np.shares_memory(p7, poses)
    np.testing.assert_allclose(se3.from_pose7(p7), poses, atol=1e-15)
    scaled = p7.copy()
    scaled[:, 3:] *= 0.995
    np.testing.assert_allclose(se3.from_pose7(scaled), poses, atol=1e-15)


@pytest.mark.parametrize("dim", [2, 3])
def test_pose7_conversions_through_group(dim):
    rng = np.random.default_rng(20)
    poses = random_se2(rng, 5) if dim == 2 else random_se3(rng, 5)
    p7 = pose_to_pose7(poses, dim)
    assert p7.shape == (5, 7)
    back = pose7_to_pose(p7, dim)
    np.testing.assert_allclose(group(dim).to_matrix(back), group(dim).to_matrix(poses),
                               atol=1e-12)
    single = pose_to_pose7(poses[0], dim)
    assert single.shape == (7,)
    np.testing.assert_allclose(single, p7[0])
