"""The ROS-free back-end: keyframing, covariance modes, closure re-anchoring, optimization
bookkeeping, outputs and persistence, in 2D and 3D (no ROS needed)."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
from trajectories import linear_trajectory

from graph_slam_backend.backend import (
    Backend,
    ClosureStatus,
    OptimizationResult,
    OptimizationStatus,
    run_optimization,
)
from graph_slam_backend.backend.closures.anchoring import ANCHOR_HORIZON_NS
from graph_slam_backend.backend.odometry.keyframing import IntervalCovariance
from graph_slam_backend.backend.odometry_history import OdometryHistory, StampOutOfRange
from graph_slam_backend.geometry import group, pose7_to_pose, pose_to_pose7, se2, se3
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.noise.information import (
    covariance_to_information,
    embed_2d,
    g2o_to_ros_covariance,
)
from graph_slam_backend.noise.propagation import propagate_covariance
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.solver.optimizer import SolverConfig, optimize

T0 = 1_700_000_000_000_000_000  # a realistic epoch stamp in ns
DT = 50_000_000  # 20 Hz
DIMS = [2, 3]


# ----------------------------------------------------------------------------- helpers
def mode(dim: int) -> str:
    return f"{dim}d"


def d_of(dim: int) -> int:
    return 3 if dim == 2 else 6


def compose(a, b, dim):
    return se2.compose(a, b) if dim == 2 else se3.compose(a, b)


def between(a, b, dim):
    return se2.between(a, b) if dim == 2 else se3.between(a, b)


def inverse(a, dim):
    return se2.inverse(a) if dim == 2 else se3.inverse(a)


def exp_pose(eps, dim):
    """Tangent vector (translation, rotation vector) -> pose (first-order Exp)."""
    eps = np.asarray(eps, float)
    if dim == 2:
        return eps.copy()
    return np.concatenate([eps[..., :3], se3.from_rotation_vector(eps[..., 3:])], -1)


def log_pose(pose, dim):
    """Pose -> tangent vector (translation, rotation vector)."""
    pose = np.asarray(pose, float)
    if dim == 2:
        return pose.copy()
    return np.concatenate([pose[..., :3], se3.to_rotation_vector(pose[..., 3:])], -1)


def right_perturb(pose, eps, dim):
    return compose(pose, exp_pose(eps, dim), dim)


def right_log(a, b, dim):
    return log_pose(between(a, b, dim), dim)


def to_cov6(cov, dim):
    """Tangent covariance (ROS order) -> ROS 6x6 message covariance."""
    return embed_2d(cov) if dim == 2 else np.asarray(cov, float)


def frame_rotation(pose, dim):
    """diag(R, 1) (2D) or diag(R, R) (3D), written out independently of the back-end."""
    if dim == 2:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    r = se3.quat_to_matrix(pose[3:])
    out = np.zeros((6, 6))
    out[:3, :3] = r
    out[3:, 3:] = r
    return out


def body_to_parent(cov, pose, dim):
    r = frame_rotation(pose, dim)
    return r @ cov @ r.T


def edge_cov_ros(backend: Backend, edge: int) -> np.ndarray:
    """The covariance of an edge back in ROS parameterization (tangent size)."""
    cov = np.linalg.inv(backend.graph.information[edge])
    return cov if backend.dim == 2 else g2o_to_ros_covariance(cov)


def random_spd(rng, d, scale=1e-3):
    a = rng.normal(size=(d, d)) * math.sqrt(scale)
    return a @ a.T + scale * 0.1 * np.eye(d)


def curvy_trajectory(n, dim, rng=None, dt=0.05):
    """A smooth trajectory (internal poses), speed about 1 m/s."""
    t = np.arange(n) * dt
    if dim == 2:
        x = 4.0 * np.sin(0.25 * t) + 0.1 * np.sin(1.3 * t)
        y = 4.0 * (1 - np.cos(0.25 * t))
        th = se2.wrap_angle(0.25 * t + 0.3 * np.sin(0.9 * t))
        return np.stack([x, y, th], -1)
    pos = np.stack([4.0 * np.sin(0.25 * t), 4.0 * (1 - np.cos(0.25 * t)), 0.2 * t], -1)
    rotvec = np.stack([0.2 * np.sin(0.7 * t), 0.15 * np.cos(0.5 * t), 0.25 * t], -1)
    return np.concatenate([pos, se3.from_rotation_vector(rotvec)], -1)


def stamps(n, start=T0, dt=DT):
    return [start + k * dt for k in range(n)]


def small_cov(dim, sigma_t=0.01, sigma_r=0.005):
    if dim == 2:
        return np.diag([sigma_t**2, sigma_t**2, sigma_r**2])
    return np.diag([sigma_t**2] * 3 + [sigma_r**2] * 3)


def feed(backend, poses, cov=None, start=T0, dt=DT):
    dim = backend.dim
    cov6 = to_cov6(small_cov(dim) if cov is None else cov, dim)
    outcomes = []
    for k, pose in enumerate(poses):
        outcomes.append(backend.add_odometry(start + k * dt, pose_to_pose7(pose, dim), cov6))
    return outcomes


def config(dim, **kw):
    return BackendConfig(mode=mode(dim), **kw)


def graph_state(backend: Backend):
    g = backend.graph
    return (
        g.num_poses, g.num_edges, g.poses.copy(), g.measurements.copy(), g.information.copy(),
        g.edge_kind.copy(), backend.keyframe_stamps(), backend.map_to_odom(),
    )


def assert_same_state(a, b):
    assert a[0] == b[0] and a[1] == b[1]
    for x, y in zip(a[2:], b[2:], strict=True):
        np.testing.assert_array_equal(x, y)


# ----------------------------------------------------------------------------- conversions
@pytest.mark.parametrize("dim", DIMS)
def test_pose7_round_trip(dim):
    poses = curvy_trajectory(50, dim)
    back = pose7_to_pose(pose_to_pose7(poses, dim), dim)
    if dim == 2:
        np.testing.assert_allclose(se2.between(poses, back), 0.0, atol=1e-12)
    else:
        np.testing.assert_allclose(back, poses, atol=1e-12)


# ----------------------------------------------------------------------------- history
def test_history_interpolation_2d_wraps_angle():
    h = OdometryHistory(3, 100)
    h.append(0, np.array([0.0, 0.0, 3.0]))
    h.append(10, np.array([1.0, 2.0, -3.0]))  # shortest turn goes through +-pi
    np.testing.assert_array_equal(h.lookup(0), [0.0, 0.0, 3.0])
    np.testing.assert_array_equal(h.lookup(10), [1.0, 2.0, -3.0])
    mid = h.lookup(5)
    np.testing.assert_allclose(mid[:2], [0.5, 1.0])
    assert abs(abs(mid[2]) - math.pi) < 1e-12
    quarter = h.lookup(np.array([2, 8]))
    np.testing.assert_allclose(se2.wrap_angle(quarter[:, 2] - 3.0), [0.4 * (2 * math.pi - 6) / 2,
                                                                     1.6 * (2 * math.pi - 6) / 2])


def test_history_slerp_and_exact_stamps_3d():
    poses = linear_trajectory(5, 3)
    h = OdometryHistory(7, 100)
    for k, p in enumerate(poses):
        h.append(k * 100, p)
    np.testing.assert_array_equal(h.lookup(np.arange(5) * 100), poses)
    finer = linear_trajectory(9, 3, dt=0.025)
    got = h.lookup(np.arange(9) * 50)
    np.testing.assert_allclose(got[:, :3], finer[:, :3], atol=1e-12)
    dots = np.abs(np.sum(got[:, 3:] * finer[:, 3:], -1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)
    q = se3.slerp(se3.identity()[3:], -se3.from_rotation_vector([0, 0, 1.0]), 0.5)
    np.testing.assert_allclose(np.abs(q @ se3.from_rotation_vector([0, 0, 0.5])), 1.0, atol=1e-12)


def test_history_bounds_and_errors():
    h = OdometryHistory(3, 4, max_age_ns=1000)
    with pytest.raises(StampOutOfRange) as err:
        h.lookup(0)
    assert err.value.reason == "empty"
    for k in range(10):
        h.append(k * 100, np.array([k, 0.0, 0.0]))
    assert len(h) == 4 and h.oldest_stamp == 600 and h.newest_stamp == 900
    for bad, reason in ((500, "too_old"), (901, "too_new")):
        with pytest.raises(StampOutOfRange) as err:
            h.lookup(bad)
        assert err.value.reason == reason
    with pytest.raises(ValueError):
        h.append(900, np.zeros(3))
    h.append(5000, np.zeros(3))  # a time jump ages everything else out
    assert len(h) == 1 and h.oldest_stamp == 5000
    big = OdometryHistory(3, 10_000)
    for k in range(25_000):  # compaction keeps the window intact
        big.append(k, np.array([k, 0.0, 0.0]))
    assert len(big) == 10_000
    np.testing.assert_array_equal(big.lookup([15_000, 24_999])[:, 0], [15_000, 24_999])


# ----------------------------------------------------------------------------- keyframes
@pytest.mark.parametrize("dim", DIMS)
def test_keyframe_distance_threshold(dim):
    n = 17
    poses = np.zeros((n, 3))
    poses[:, 0] = 0.125 * np.arange(n)  # exact binary steps
    if dim == 3:
        poses = np.concatenate([poses[:, :2], np.zeros((n, 1)), np.tile([0, 0, 0, 1.0], (n, 1))], 1)
    b = Backend(config(dim, keyframe_distance=0.5, keyframe_angle=10.0))
    outcomes = feed(b, poses)
    made = [k for k, o in enumerate(outcomes) if o.keyframe is not None]
    assert made == [0, 4, 8, 12, 16]
    np.testing.assert_array_equal(b.keyframe_stamps(), [T0 + k * DT for k in made])
    assert b.counters["keyframes"] == 5 and b.graph.num_edges == 4
    assert b.graph.fixed.tolist() == [True, False, False, False, False]


@pytest.mark.parametrize("dim", DIMS)
def test_keyframe_angle_threshold(dim):
    n = 13
    yaw = 0.1 * np.arange(n)
    poses = np.stack([np.zeros(n), np.zeros(n), yaw], -1)
    if dim == 3:
        poses = np.concatenate([np.zeros((n, 3)), se3.from_rotation_vector(
            np.outer(yaw, [0.0, 0.6, 0.8]))], 1)
    b = Backend(config(dim, keyframe_distance=10.0, keyframe_angle=0.35))
    made = [k for k, o in enumerate(feed(b, poses)) if o.keyframe is not None]
    assert made == [0, 4, 8, 12]


@pytest.mark.parametrize("dim", DIMS)
def test_keyframe_time_threshold_and_disabled(dim):
    still = np.zeros((13, 3)) if dim == 2 else se3.identity((13,))
    b = Backend(config(dim, keyframe_time=0.2))  # 4 messages at 20 Hz
    made = [k for k, o in enumerate(feed(b, still)) if o.keyframe is not None]
    assert made == [0, 4, 8, 12]
    b = Backend(config(dim, keyframe_time=0.0))
    made = [k for k, o in enumerate(feed(b, still)) if o.keyframe is not None]
    assert made == [0]


@pytest.mark.parametrize("dim", DIMS)
def test_zero_thresholds_make_every_message_a_keyframe(dim):
    poses = curvy_trajectory(20, dim)
    b = Backend(config(dim, keyframe_distance=0.0, keyframe_angle=0.0))
    assert all(o.keyframe == k for k, o in enumerate(feed(b, poses)))
    np.testing.assert_allclose(b.keyframe_odometry_poses(), poses, atol=1e-12)


@pytest.mark.parametrize("dim", DIMS)
def test_non_keyframe_messages_do_not_touch_the_graph(dim):
    b = Backend(config(dim))
    poses = curvy_trajectory(400, dim)
    versions = []
    for k, pose in enumerate(poses):
        out = b.add_odometry(T0 + k * DT, pose_to_pose7(pose, dim), to_cov6(small_cov(dim), dim))
        versions.append((out.keyframe is not None, b.graph.structure_version))
    changes = [kf for (kf, v), (_, v0) in zip(versions[1:], versions[:-1], strict=True) if v != v0]
    assert all(changes) and len(changes) == b.num_keyframes - 1


@pytest.mark.parametrize("dim", DIMS)
def test_odometry_edge_measurement_and_new_keyframe_start(dim):
    poses = curvy_trajectory(200, dim)
    b = Backend(config(dim))
    feed(b, poses)
    odom = b.keyframe_odometry_poses()
    np.testing.assert_allclose(
        b.graph.measurements, between(odom[:-1], odom[1:], dim), atol=1e-12
    )
    assert (b.graph.edge_kind == EdgeKind.ODOMETRY).all()
    # Move the estimate as an optimization would; the next keyframe starts from it.
    shifted = b.graph.poses.copy()
    shifted[-1] = compose(shifted[-1], exp_pose([0.3, -0.2, 0.1, 0.0, 0.0, 0.05][: d_of(dim)],
                                                 dim), dim)
    b.graph.set_poses(shifted)
    more = curvy_trajectory(260, dim)[200:]
    feed(b, more, start=T0 + 200 * DT)
    n0 = shifted.shape[0]
    expected = compose(shifted[-1], between(odom[-1], b.keyframe_odometry_poses()[n0], dim), dim)
    np.testing.assert_allclose(b.graph.poses[n0], expected, atol=1e-12)


# ----------------------------------------------------------------------------- covariance modes
def simulate_increments(rng, n, dim):
    steps = []
    for _ in range(n):
        if dim == 2:
            steps.append(np.array([0.05 + 0.02 * rng.random(), 0.01 * rng.normal(),
                                   0.1 * rng.normal()]))
        else:
            steps.append(exp_pose(np.concatenate([[0.05, 0.0, 0.0] + 0.02 * rng.normal(size=3),
                                                  0.1 * rng.normal(size=3)]), 3))
    return steps


@pytest.mark.parametrize("dim", DIMS)
def test_delta_covariance_compounding_matches_recursion_and_monte_carlo(dim):
    rng = np.random.default_rng(1)
    n, d = 12, d_of(dim)
    steps = simulate_increments(rng, n, dim)
    covs = [random_spd(rng, d, 1e-4) for _ in range(n)]
    # keyframe exactly after n messages, by time only
    b = Backend(config(dim, keyframe_distance=math.inf, keyframe_angle=math.inf,
                       keyframe_time=n * DT / 1e9))
    pose = se2.identity() if dim == 2 else se3.identity()
    b.add_odometry(T0, pose_to_pose7(pose, dim), to_cov6(random_spd(rng, d), dim))
    chain = [pose]
    for k in range(n):
        pose = compose(pose, steps[k], dim)
        chain.append(pose)
        out = b.add_odometry(T0 + (k + 1) * DT, pose_to_pose7(pose, dim), to_cov6(covs[k], dim))
    assert out.keyframe == 1 and b.graph.num_edges == 1
    got = edge_cov_ros(b, 0)
    # the textbook recursion Cov_{k+1} = Ad(d^-1) Cov_k Ad(d^-1)^T + C_d
    rec = np.zeros((d, d))
    for k in range(n):
        a = group(dim).adjoint(inverse(steps[k], dim))
        rec = a @ rec @ a.T + covs[k]
    np.testing.assert_allclose(got, rec, rtol=1e-8, atol=1e-14)
    # Monte Carlo
    samples = 20000
    total = between(chain[0], chain[-1], dim)
    noisy = np.broadcast_to(se2.identity() if dim == 2 else se3.identity(), (samples,
                                                                              3 if dim == 2 else 7))
    for k in range(n):
        eps = rng.multivariate_normal(np.zeros(d), covs[k], size=samples)
        noisy = right_perturb(compose(noisy, steps[k], dim), eps, dim)
    err = right_log(total, noisy, dim)
    mc = np.cov(err.T)
    assert np.linalg.norm(mc - got) / np.linalg.norm(got) < 0.05


@pytest.mark.parametrize("dim", DIMS)
def test_absolute_covariance_derivation(dim):
    rng = np.random.default_rng(2)
    d = d_of(dim)
    o_i = curvy_trajectory(40, dim)[17]
    step = simulate_increments(rng, 1, dim)[0]
    o_j = compose(o_i, step, dim)
    cov_i_body = random_spd(rng, d, 1e-3)
    cov_d = random_spd(rng, d, 1e-4)
    a = group(dim).adjoint(inverse(step, dim))
    cov_j_body = a @ cov_i_body @ a.T + cov_d
    b = Backend(config(dim, odometry_covariance="absolute", keyframe_distance=0.0))
    b.add_odometry(T0, pose_to_pose7(o_i, dim), to_cov6(body_to_parent(cov_i_body, o_i, dim), dim))
    b.add_odometry(T0 + DT, pose_to_pose7(o_j, dim),
                   to_cov6(body_to_parent(cov_j_body, o_j, dim), dim))
    np.testing.assert_allclose(edge_cov_ros(b, 0), cov_d, rtol=1e-7, atol=1e-13)
    # A covariance that does not grow is floored to stay positive definite.
    floor = 1e-6
    b.add_odometry(T0 + 2 * DT, pose_to_pose7(compose(o_j, step, dim), dim),
                   to_cov6(body_to_parent(cov_j_body, compose(o_j, step, dim), dim) * 0.5, dim))
    cov = edge_cov_ros(b, 1)
    assert np.linalg.eigvalsh(cov).min() >= floor * (1 - 1e-6)
    assert np.isfinite(b.graph.information[1]).all()


@pytest.mark.parametrize("dim", DIMS)
def test_fixed_covariance_ignores_messages(dim):
    std = [0.1, 0.2, 0.3, 0.01, 0.02, 0.03]
    b = Backend(config(dim, odometry_covariance="fixed", keyframe_distance=0.0,
                       odometry_stddev=std))
    poses = curvy_trajectory(5, dim)
    nan_cov = np.full((6, 6), np.nan)
    for k, p in enumerate(poses):
        assert b.add_odometry(T0 + k * DT, pose_to_pose7(p, dim), nan_cov).accepted
    expected = np.diag(np.square(std if dim == 3 else [std[0], std[1], std[5]]))
    for e in range(4):
        np.testing.assert_allclose(edge_cov_ros(b, e), expected, rtol=1e-10)


@pytest.mark.parametrize("dim", DIMS)
def test_unknown_odometry_covariance_default_warned_once_or_rejected(dim, caplog):
    std = [0.1, 0.1, 0.1, 0.02, 0.02, 0.02]
    b = Backend(config(dim, keyframe_distance=0.0, odometry_stddev=std))
    poses = curvy_trajectory(6, dim)
    with caplog.at_level(logging.WARNING, logger="graph_slam_backend.backend.facade"):
        for k, p in enumerate(poses):
            assert b.add_odometry(T0 + k * DT, pose_to_pose7(p, dim), np.zeros(36)).accepted
    assert sum("all zero" in r.getMessage() for r in caplog.records) == 1
    assert b.counters["odometry_default_covariance"] == 5
    expected = np.diag(np.square(std if dim == 3 else [std[0], std[1], std[5]]))
    np.testing.assert_allclose(edge_cov_ros(b, 4), expected, rtol=1e-10)
    r = Backend(config(dim, unknown_covariance_odometry="reject"))
    out = r.add_odometry(T0, pose_to_pose7(poses[0], dim), np.zeros(36))
    assert not out.accepted and out.reason == "all_zero"
    assert r.counters["odometry_rejected_all_zero"] == 1 and r.num_keyframes == 0


@pytest.mark.parametrize("dim", DIMS)
def test_rejected_odometry_changes_nothing(dim, caplog):
    b = Backend(config(dim))
    poses = curvy_trajectory(100, dim)
    feed(b, poses)
    before = graph_state(b)
    last = T0 + 99 * DT
    good_cov = to_cov6(small_cov(dim), dim)
    not_psd = good_cov.copy()
    not_psd[0, 1] = not_psd[1, 0] = 1.0
    asym = good_cov.copy()
    asym[0, 1] = 1e-5
    nan_cov = good_cov.copy()
    nan_cov[0, 0] = np.nan
    neg = good_cov.copy()
    neg[0, 0] = -1e-4
    nxt = pose_to_pose7(curvy_trajectory(101, dim)[100], dim)
    bad_q = nxt.copy()
    bad_q[3:] *= 2.0
    nan_pose = nxt.copy()
    nan_pose[0] = np.nan
    cases = [
        ((last, nxt, good_cov), {}, "duplicate_stamp"),
        ((last - DT // 2, nxt, good_cov), {}, "out_of_order"),
        ((last + DT, nan_pose, good_cov), {}, "invalid_pose"),
        ((last + DT, bad_q, good_cov), {}, "invalid_pose"),
        ((last + DT, nxt, nan_cov), {}, "non_finite"),
        ((last + DT, nxt, not_psd), {}, "not_positive_semidefinite"),
        ((last + DT, nxt, asym), {}, "not_symmetric"),
        ((last + DT, nxt, neg), {}, "negative_variance"),
        ((last + DT, nxt, np.zeros(35)), {}, "bad_shape"),
        ((last + DT, nxt, good_cov), {"frame_id": "world"}, "bad_frame"),
        ((last + DT, nxt, good_cov), {"child_frame_id": "laser"}, "bad_frame"),
    ]
    for args, kwargs, reason in cases:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="graph_slam_backend.backend.facade"):
            out = b.add_odometry(*args, **kwargs)
        assert not out.accepted and out.reason == reason, (reason, out)
        assert any(reason in r.getMessage() for r in caplog.records)
        assert_same_state(before, graph_state(b))
    counters = b.counters
    assert counters["odometry_rejected_bad_frame"] == 2
    assert counters["odometry_rejected_invalid_pose"] == 2
    assert counters["odometry_received"] == 100 + len(cases)
    assert counters["odometry_accepted"] == 100
    assert b.add_odometry(last + DT, nxt, good_cov, "odom", "base_link").accepted


# ----------------------------------------------------------------------------- loop closures
def closure_cov(dim, rng):
    return random_spd(rng, d_of(dim), 1e-3)


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("trajectory", ["curvy_message_stamps", "linear_any_stamps"])
def test_closure_reanchoring_is_exact(dim, trajectory):
    """Truth known everywhere: odometry is exact, so Z_kl must equal between(O_k, O_l)."""
    rng = np.random.default_rng(3)
    n = 300
    if trajectory == "curvy_message_stamps":
        truth = curvy_trajectory(n, dim)
        fine, sub = truth, 1
    else:
        fine = linear_trajectory(4 * n, dim, dt=0.05 / 4)  # truth at quarter stamps
        truth, sub = fine[::4], 4
    b = Backend(config(dim, keyframe_distance=0.7, keyframe_angle=0.5))
    feed(b, truth)
    kf = b.keyframe_stamps()
    odom = b.keyframe_odometry_poses()
    assert b.num_keyframes > 8
    for _ in range(10):
        i, j = sorted(rng.choice(np.arange(1, sub * (n - 1)), size=2, replace=False))
        ti, tj = T0 + i * DT // sub, T0 + j * DT // sub
        # each stamp to the nearest keyframe (ties: the older), the newer one's among those
        # up to ANCHOR_HORIZON_NS after it, and k never after l
        reach = kf[kf <= tj + ANCHOR_HORIZON_NS]
        l_ = int(np.argmin(np.abs(reach - tj)))
        k = min(int(np.argmin(np.abs(kf - ti))), l_)
        if k == l_:
            continue
        z = between(fine[i], fine[j], dim)
        cov = closure_cov(dim, rng)
        out = b.add_loop_closure(ti, tj, pose_to_pose7(z, dim), to_cov6(cov, dim))
        assert out.accepted, out
        assert out.keyframes == (k, l_)
        expected = between(odom[k], odom[l_], dim)
        got = b.graph.measurements[out.edge]
        if dim == 2:
            np.testing.assert_allclose(se2.between(expected, got), 0.0, atol=1e-9)
        else:
            np.testing.assert_allclose(log_pose(se3.between(expected, got), 3), 0.0, atol=1e-9)


@pytest.mark.parametrize("dim", DIMS)
def test_closure_anchoring_does_not_depend_on_arrival_order(dim):
    """A closure sent as soon as the odometry covers its newer stamp, or at the end, lands on
    the same keyframes with the same measurement (node and replay interleave differently)."""
    rng = np.random.default_rng(5)
    n = 300
    fine = linear_trajectory(4 * n, dim, dt=0.05 / 4)  # truth at quarter stamps
    truth = fine[::4]
    pairs = [sorted(rng.choice(np.arange(8, 4 * (n - 1)), size=2, replace=False))
             for _ in range(25)]
    closures = [(T0 + i * DT // 4, T0 + j * DT // 4,
                 pose_to_pose7(between(fine[i], fine[j], dim), dim),
                 to_cov6(closure_cov(dim, rng), dim)) for i, j in pairs]
    early = Backend(config(dim, keyframe_distance=0.7, keyframe_angle=0.5))
    late = Backend(config(dim, keyframe_distance=0.7, keyframe_angle=0.5))
    for m, pose in enumerate(truth):  # early: each closure right after its newer stamp
        feed(early, pose[None], start=T0 + m * DT)
        for ti, tj, z, cov in closures:
            if T0 + (m - 1) * DT < tj <= T0 + m * DT:
                early.add_loop_closure(ti, tj, z, cov)
    feed(late, truth)
    for ti, tj, z, cov in closures:
        late.add_loop_closure(ti, tj, z, cov)
    got = [b.loop_closure_stamps() for b in (early, late)]
    assert len(got[0]) == len(got[1]) >= 15
    for b_edges in zip(*(sorted(g, key=g.get) for g in got), strict=True):
        e0, e1 = b_edges
        assert got[0][e0] == got[1][e1]
        assert (early.graph.edge_i[e0], early.graph.edge_j[e0]) == \
            (late.graph.edge_i[e1], late.graph.edge_j[e1])
        np.testing.assert_allclose(early.graph.measurements[e0], late.graph.measurements[e1],
                                   atol=1e-12)


@pytest.mark.parametrize("dim", DIMS)
def test_closure_covariance_follows_the_reanchoring_map(dim):
    """C_kl = J C J^T with J the numerical Jacobian of eps -> Z_kl^-1 A Z Exp(eps) B."""
    rng = np.random.default_rng(4)
    truth = curvy_trajectory(200, dim)
    b = Backend(config(dim, keyframe_distance=1.0))
    feed(b, truth)
    kf = b.keyframe_stamps()
    odom = b.keyframe_odometry_poses()
    i, j = 23, 171  # not keyframe stamps
    ti, tj = T0 + i * DT, T0 + j * DT
    assert ti not in kf and tj not in kf
    z = right_perturb(between(truth[i], truth[j], dim), 0.01 * rng.normal(size=d_of(dim)), dim)
    cov_parent = closure_cov(dim, rng)  # along the axes of the robot frame at t_i
    out = b.add_loop_closure(ti, tj, pose_to_pose7(z, dim), to_cov6(cov_parent, dim))
    assert out.accepted
    k, l_ = out.keyframes
    a = between(odom[k], truth[i], dim)
    bb = between(truth[j], odom[l_], dim)
    z_kl = compose(compose(a, z, dim), bb, dim)
    np.testing.assert_allclose(b.graph.measurements[out.edge], z_kl, atol=1e-12)
    d = d_of(dim)
    jac = np.zeros((d, d))
    h = 1e-6
    for c in range(d):
        e = np.zeros(d)
        e[c] = h
        plus = right_log(z_kl, compose(compose(a, right_perturb(z, e, dim), dim), bb, dim), dim)
        minus = right_log(z_kl, compose(compose(a, right_perturb(z, -e, dim), dim), bb, dim), dim)
        jac[:, c] = (plus - minus) / (2 * h)
    r = frame_rotation(z, dim)
    cov_body = r.T @ cov_parent @ r
    np.testing.assert_allclose(edge_cov_ros(b, out.edge), jac @ cov_body @ jac.T,
                               rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("dim", DIMS)
def test_waiting_closures_and_queue_overflow(dim):
    truth = curvy_trajectory(200, dim)
    b = Backend(config(dim, closure_queue_size=2))
    feed(b, truth[:100])
    cov6 = to_cov6(small_cov(dim), dim)
    before = graph_state(b)
    z = pose_to_pose7(between(truth[10], truth[150], dim), dim)
    z2 = pose_to_pose7(between(truth[20], truth[199], dim), dim)
    assert b.add_loop_closure(T0 + 10 * DT, T0 + 150 * DT, z, cov6).status == "queued"
    assert b.add_loop_closure(T0 + 20 * DT, T0 + 199 * DT, z2, cov6).status == "queued"
    over = b.add_loop_closure(T0 + 30 * DT, T0 + 160 * DT, z, cov6)
    assert over.status == "rejected" and over.reason == "queue_full"
    assert b.pending_closures == 2
    assert b.counters["closures_queued"] == 2
    assert b.counters["closures_rejected_queue_full"] == 1
    assert_same_state(before, graph_state(b))
    added = [o.closures_added for o in feed(b, truth[100:], start=T0 + 100 * DT)]
    # inserted once covered and its anchor settled: a keyframe at or after its stamp, or
    # ANCHOR_HORIZON_NS (20 messages) of odometry past it
    assert sum(added) == 1 and 50 <= added.index(1) <= 50 + ANCHOR_HORIZON_NS // DT
    assert b.pending_closures == 1  # the one at the last stamp waits for a later keyframe
    assert b.end_of_input() == 1  # until no more odometry comes
    assert b.pending_closures == 0
    assert b.counters["closures_accepted"] == 2
    assert (b.graph.edge_kind == EdgeKind.LOOP_CLOSURE).sum() == 2


@pytest.mark.parametrize("dim", DIMS)
def test_rejected_closures_leave_graph_and_estimate_unchanged(dim, caplog):
    rng = np.random.default_rng(5)
    truth = curvy_trajectory(300, dim)
    b = Backend(config(dim, odometry_history_size=100))
    feed(b, truth)
    z = pose_to_pose7(between(truth[250], truth[290], dim), dim)
    good = to_cov6(closure_cov(dim, rng), dim)
    z210 = pose_to_pose7(between(truth[210], truth[290], dim), dim)
    assert b.add_loop_closure(T0 + 210 * DT, T0 + 290 * DT, z210, good).accepted
    assert b.optimize_now().closures_rejected == 0
    before = graph_state(b)
    nan_cov = good.copy()
    nan_cov[1, 1] = np.nan
    not_pd = good.copy()
    not_pd[0, 1] = not_pd[1, 0] = 10.0
    bad_q = z.copy()
    bad_q[3:] = 0.0
    kf = b.keyframe_stamps()
    old = next(T0 + i * DT for i in range(15, 150) if T0 + i * DT not in kf)
    cases = [
        ((old, T0 + 290 * DT, z, good), {}, "too_old"),
        ((T0 + 250 * DT, T0 + 290 * DT, z, good), {"frame_id": "odom"}, "bad_frame"),
        ((T0 + 290 * DT, T0 + 250 * DT, z, good), {}, "stamp_order"),
        ((T0 + 250 * DT, T0 + 250 * DT, z, good), {}, "stamp_order"),
        ((T0 + 250 * DT, T0 + 290 * DT, z, nan_cov), {}, "non_finite"),
        ((T0 + 250 * DT, T0 + 290 * DT, z, not_pd), {}, "not_positive_semidefinite"),
        ((T0 + 250 * DT, T0 + 290 * DT, z, np.zeros((6, 6))), {}, "all_zero"),
        ((T0 + 250 * DT, T0 + 290 * DT, bad_q, good), {}, "invalid_pose"),
        ((int(kf[-1]), int(kf[-1]) + DT, z, good), {}, "self_loop"),
        ((T0 - 10 * DT, T0 + 290 * DT, z, good), {}, "unknown_stamp"),
    ]
    for args, kwargs, reason in cases:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="graph_slam_backend.backend.facade"):
            out = b.add_loop_closure(*args, **kwargs)
        assert out.status == "rejected" and out.reason == reason, (reason, out)
        assert any(reason in r.getMessage() for r in caplog.records)
        assert_same_state(before, graph_state(b))
        assert not b.needs_optimization
    counters = b.counters
    assert counters["closures_rejected_stamp_order"] == 2
    for _, _, reason in cases:
        assert counters[f"closures_rejected_{reason}"] >= 1
    assert counters["closures_accepted"] == 1
    rejected = b.graph_segments().rejected
    assert rejected.shape[1:] == (2, 3) and rejected.shape[0] >= 4
    # a keyframe's own stamp resolves even after the history dropped it
    old_kf = int(kf[2])
    assert old_kf < T0 + 200 * DT
    zk = pose_to_pose7(between(truth[(old_kf - T0) // DT], truth[290], dim), dim)
    assert b.add_loop_closure(old_kf, T0 + 290 * DT, zk, good).accepted


@pytest.mark.parametrize("dim", DIMS)
def test_unknown_closure_covariance_default_policy(dim):
    truth = curvy_trajectory(200, dim)
    std = [0.2, 0.2, 0.2, 0.1, 0.1, 0.1]
    b = Backend(config(dim, unknown_covariance_loop="default", loop_default_stddev=std))
    feed(b, truth)
    z = pose_to_pose7(between(truth[20], truth[180], dim), dim)
    out = b.add_loop_closure(T0 + 20 * DT, T0 + 180 * DT, z, np.zeros(36))
    assert out.accepted
    assert b.counters["closures_default_covariance"] == 1
    assert np.isfinite(b.graph.information[out.edge]).all()


# ----------------------------------------------------------------------------- end to end
def simulated_run(dim, n=160, seed=7):
    """Noisy odometry increments and loop closures along a trajectory that loops twice."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 2 * np.pi / 80
    if dim == 2:
        truth = np.stack([5 * np.sin(t), 5 * (1 - np.cos(t)), se2.wrap_angle(t)], -1)
    else:
        pos = np.stack([5 * np.sin(t), 5 * (1 - np.cos(t)), 0.3 * np.sin(0.5 * t)], -1)
        truth = np.concatenate([pos, se3.from_rotation_vector(np.stack(
            [0.05 * np.sin(t), 0.05 * np.cos(t), t], -1))], -1)
    d = d_of(dim)
    odo_cov = small_cov(dim, 0.02, 0.004)
    loop_cov = small_cov(dim, 0.05, 0.01)  # isotropic: the same along any axes
    odom = [truth[0]]
    increments = []
    for m in range(1, n):
        inc = right_perturb(between(truth[m - 1], truth[m], dim),
                            rng.multivariate_normal(np.zeros(d), odo_cov), dim)
        increments.append(inc)
        odom.append(compose(odom[-1], inc, dim))
    loops = []
    for j in range(90, n, 3):
        i = j - 80
        z = right_perturb(between(truth[i], truth[j], dim),
                          rng.multivariate_normal(np.zeros(d), loop_cov), dim)
        loops.append((i, j, z))
    return np.array(odom), increments, loops, odo_cov, loop_cov


@pytest.mark.parametrize("dim", DIMS)
def test_end_to_end_equals_batch_optimization(dim):
    odom, increments, loops, odo_cov, loop_cov = simulated_run(dim)
    n = odom.shape[0]
    # plain least squares, as the batch reference below (the default kernel differs slightly)
    cfg = config(dim, keyframe_distance=0.0, keyframe_angle=0.0, max_iterations=50,
                 loop_closure_kernel="none")
    b = Backend(cfg)
    loop_at = {j: (i, z) for i, j, z in loops}
    for m in range(n):
        b.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), to_cov6(odo_cov, dim))
        if m in loop_at:
            i, z = loop_at[m]
            assert b.add_loop_closure(T0 + i * DT, T0 + m * DT, pose_to_pose7(z, dim),
                                      to_cov6(loop_cov, dim)).accepted
    assert b.num_keyframes == n and b.needs_optimization
    # the same graph, built directly
    g = PoseGraph(dim)
    g.add_poses(odom)
    g.set_fixed([0])
    info_odo = covariance_to_information(to_cov6(odo_cov, dim), mode(dim))
    info_loop = covariance_to_information(to_cov6(loop_cov, dim), mode(dim))
    for m in range(1, n):  # edges in arrival order, as the stream delivered them
        g.add_edge(m - 1, m, increments[m - 1], info_odo)
        if m in loop_at:
            i, z = loop_at[m]
            g.add_edge(i, m, z, info_loop, EdgeKind.LOOP_CLOSURE)
    np.testing.assert_array_equal(b.graph.edge_kind, g.edge_kind)
    np.testing.assert_array_equal(b.graph.edge_i, g.edge_i)
    np.testing.assert_allclose(b.graph.measurements, g.measurements, atol=1e-9)
    np.testing.assert_allclose(b.graph.information, g.information, rtol=1e-9, atol=1e-6)
    batch = optimize(g, SolverConfig(max_iterations=50, initialization="none"))
    summary = b.optimize_now()
    assert summary.accepted and summary.keyframes == n and summary.edges == g.num_edges
    assert summary.chi2_final < summary.chi2_initial
    assert batch.status == "converged"
    np.testing.assert_allclose(b.keyframe_poses(), batch.poses, atol=1e-6)
    assert not b.needs_optimization and b.counters["optimizations"] == 1


# ----------------------------------------------------------------------------- optimization
def backend_with_loop(dim, n=200):
    odom, _, loops, odo_cov, loop_cov = simulated_run(dim, n=n)
    b = Backend(config(dim, keyframe_distance=0.3))
    for m in range(n):
        b.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), to_cov6(odo_cov, dim))
    for i, j, z in loops:
        b.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                           to_cov6(loop_cov, dim))
    return b, odom


@pytest.mark.parametrize("dim", DIMS)
def test_prepare_run_apply_rebases_new_keyframes(dim):
    b, _ = backend_with_loop(dim)
    assert b.counters["closures_accepted"] > 5
    snapshot = b.prepare_optimization()
    n = snapshot.num_keyframes
    # the robot keeps going while the solver runs
    more = curvy_trajectory(120, dim)
    last_odom = b.keyframe_odometry_poses()[-1]
    start = b.last_odometry_stamp + DT
    for k, p in enumerate(more):
        b.add_odometry(start + k * DT, pose_to_pose7(compose(last_odom, p, dim), dim),
                       to_cov6(small_cov(dim), dim))
    assert b.num_keyframes > n + 3
    result = run_optimization(snapshot)
    assert result.poses.shape[0] == n
    summary = b.apply_optimization(snapshot, result)
    assert summary.accepted and summary.rebased == b.num_keyframes - n
    poses = b.keyframe_poses()
    np.testing.assert_allclose(poses[:n], result.poses, atol=0)
    odom = b.keyframe_odometry_poses()
    rebased = compose(result.poses[n - 1], between(odom[n - 1], odom[n:], dim), dim)
    np.testing.assert_allclose(poses[n:], rebased, atol=1e-12)
    assert b.needs_optimization  # the odometry edges added meanwhile are not optimized yet
    final = b.optimize_now()
    assert final.accepted and not b.needs_optimization
    # odometry edges added after the snapshot are satisfied exactly by re-basing
    assert final.chi2_initial == pytest.approx(summary.chi2_final, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("dim", DIMS)
def test_failed_or_stale_results_keep_the_estimate(dim):
    b, _ = backend_with_loop(dim)
    snapshot = b.prepare_optimization()
    before = graph_state(b)
    bad = OptimizationResult(poses=np.full_like(snapshot.graph.poses, np.nan), status="converged",
                             message="nan", iterations=3, chi2_initial=1.0, chi2_final=np.nan)
    summary = b.apply_optimization(snapshot, bad)
    assert not summary.accepted and b.counters["optimizations_failed"] == 1
    assert_same_state(before, graph_state(b))
    failed = OptimizationResult(poses=snapshot.graph.poses + 1.0, status="failed",
                                message="singular", iterations=1, chi2_initial=1.0,
                                chi2_final=1.0)
    assert not b.apply_optimization(snapshot, failed).accepted
    assert b.counters["optimizations_failed"] == 2
    assert_same_state(before, graph_state(b))
    assert not b.needs_optimization  # no busy retry until the graph changes
    snapshot = b.prepare_optimization()
    result = run_optimization(snapshot)
    b.reset()
    assert b.apply_optimization(snapshot, result).status == "stale"
    assert b.num_keyframes == 0 and b.graph.num_poses == 0


@pytest.mark.parametrize("dim", DIMS)
def test_outputs_map_to_odom_corrected_pose_segments(dim):
    b = Backend(config(dim))
    assert b.corrected_pose() is None
    np.testing.assert_array_equal(b.map_to_odom(), [0, 0, 0, 0, 0, 0, 1])
    b, odom = backend_with_loop(dim)
    b.optimize_now()
    x = b.keyframe_poses()[-1]
    o = b.keyframe_odometry_poses()[-1]
    m2o = pose7_to_pose(b.map_to_odom(), dim)
    np.testing.assert_allclose(compose(m2o, o, dim), x, atol=1e-9)
    stamp, pose7, cov6 = b.corrected_pose()
    assert stamp == b.last_odometry_stamp
    expected = compose(m2o, odom[-1], dim)
    np.testing.assert_allclose(pose7_to_pose(pose7, dim)[:3], expected[:3], atol=1e-9)
    assert cov6.shape == (6, 6)
    np.testing.assert_allclose(cov6, cov6.T, atol=1e-15)
    assert np.linalg.eigvalsh(cov6).min() > 0
    seg = b.graph_segments()
    assert seg.positions.shape == (b.num_keyframes, 3)
    assert seg.odometry.shape == (b.num_keyframes - 1, 2, 3)
    assert seg.loops.shape == (b.counters["closures_accepted"], 2, 3)
    np.testing.assert_allclose(seg.odometry[0, 1], seg.positions[1])


# The incremental optimizer's marginal is its Bayes tree's root at the linearization points,
# which the refinement leaves within a last Gauss-Newton step of the estimate.
OPTIMIZER_TOLERANCES = {"batch": (1e-9, 1e-15), "incremental": (1e-6, 1e-9)}  # rtol, atol


@pytest.mark.parametrize("optimizer", ["batch", "incremental"])
@pytest.mark.parametrize("dim", DIMS)
def test_corrected_pose_covariance_at_a_keyframe_is_the_marginal(dim, optimizer):
    from graph_slam_backend.solver.marginals import marginal_covariances

    odom, _, loops, odo_cov, loop_cov = simulated_run(dim, n=160)
    b = Backend(config(dim, keyframe_distance=0.0, optimizer=optimizer))
    rtol, atol = OPTIMIZER_TOLERANCES[optimizer]
    for m in range(100):
        b.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), to_cov6(odo_cov, dim))
    for i, j, z in loops:
        if j < 100:
            assert b.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                                      to_cov6(loop_cov, dim)).accepted
    b.optimize_now()
    b.corrected_pose()  # the marginal is computed here, then propagated to new keyframes
    for m in range(100, 160):
        b.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), to_cov6(odo_cov, dim))
    _, _, cov6 = b.corrected_pose()
    marginal = marginal_covariances(b.graph, [b.num_keyframes - 1])[0]
    if dim == 2:  # 2D marginals are along the map axes already
        np.testing.assert_allclose(cov6[np.ix_([0, 1, 5], [0, 1, 5])], marginal, rtol=rtol,
                                   atol=atol)
    else:  # body frame, g2o parameterization -> map axes, ROS parameterization
        expected = body_to_parent(g2o_to_ros_covariance(marginal), b.keyframe_poses()[-1], 3)
        np.testing.assert_allclose(cov6, expected, rtol=rtol, atol=atol)


# ----------------------------------------------------------------------------- persistence
@pytest.mark.parametrize("dim", DIMS)
def test_save_load_round_trip_resumes(dim, tmp_path):
    odom, _, loops, odo_cov, loop_cov = simulated_run(dim, n=200)
    cfg = config(dim, keyframe_distance=0.4)
    cov6 = to_cov6(odo_cov, dim)
    half = 117

    def run(backend, lo, hi):
        for m in range(lo, hi):
            backend.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), cov6)

    a = Backend(cfg)
    run(a, 0, half)
    path = tmp_path / "graph.g2o"
    sidecar = a.save(path)
    assert sidecar == tmp_path / "graph.g2o.json" and path.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["graph.g2o", "graph.g2o.json"]
    b = Backend.load(path, cfg)
    assert b.counters == a.counters
    np.testing.assert_array_equal(b.keyframe_stamps(), a.keyframe_stamps())
    run(a, half, 200)
    run(b, half, 200)
    kf = a.keyframe_stamps()
    # closures from a keyframe stamp before the save to a stamp after it
    for i, j, z in loops:
        if T0 + i * DT in kf and j > half:
            for x in (a, b):
                assert x.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                                          to_cov6(loop_cov, dim)).accepted
    assert a.graph.num_edges == b.graph.num_edges > a.num_keyframes - 1
    np.testing.assert_array_equal(b.keyframe_stamps(), a.keyframe_stamps())
    np.testing.assert_allclose(b.graph.measurements, a.graph.measurements, atol=1e-12)
    np.testing.assert_allclose(b.graph.information, a.graph.information, rtol=1e-9)
    np.testing.assert_array_equal(b.graph.edge_kind, a.graph.edge_kind)
    np.testing.assert_array_equal(b.graph.fixed, a.graph.fixed)
    a.optimize_now()
    b.optimize_now()
    np.testing.assert_allclose(b.keyframe_poses(), a.keyframe_poses(), atol=1e-9)
    # a non-keyframe stamp from before the resume is no longer in the history
    i = next(i for i in range(10, half) if T0 + i * DT not in kf)
    z = pose_to_pose7(between(odom[i], odom[190], dim), dim)
    assert b.add_loop_closure(T0 + i * DT, T0 + 190 * DT, z, to_cov6(loop_cov, dim)).reason \
        == "too_old"


@pytest.mark.parametrize("dim", DIMS)
def test_load_restart_reanchors_odometry(dim, tmp_path):
    truth = curvy_trajectory(200, dim)
    cfg = config(dim, resume_odometry="restart")
    a = Backend(cfg)
    feed(a, truth[:100])
    a.optimize_now()
    path = tmp_path / "run.g2o"
    a.save(path)
    b = Backend.load(path, cfg)
    x_last = b.keyframe_poses()[-1]
    # the front-end restarted: its odom frame starts again at the identity
    restarted = between(truth[100], truth[100:], dim)
    outcomes = feed(b, restarted, start=T0 + 100 * DT)
    assert outcomes[0].accepted and outcomes[0].keyframe is None
    n0 = a.num_keyframes
    assert b.num_keyframes > n0
    new_odom = b.keyframe_odometry_poses()[n0]
    np.testing.assert_allclose(b.keyframe_poses()[n0],
                               compose(x_last, between(restarted[0], new_odom, dim), dim),
                               atol=1e-12)
    # stamps from before the restart resolve only at keyframe stamps
    kf = a.keyframe_stamps()
    i = next(i for i in range(10, 100) if T0 + i * DT not in kf)
    z = pose_to_pose7(between(truth[i], truth[180], dim), dim)
    cov6 = to_cov6(small_cov(dim), dim)
    assert b.add_loop_closure(T0 + i * DT, T0 + 180 * DT, z, cov6).reason == "too_old"
    k = int(kf[3])
    zk = pose_to_pose7(between(truth[(k - T0) // DT], truth[180], dim), dim)
    out = b.add_loop_closure(k, T0 + 180 * DT, zk, cov6)
    assert out.accepted and out.keyframes[0] == 3


def test_load_refuses_mismatched_files(tmp_path):
    a = Backend(config(2))
    feed(a, curvy_trajectory(50, 2))
    path = tmp_path / "g.g2o"
    a.save(path)
    with pytest.raises(ValueError, match="mode"):
        Backend.load(path, config(3))
    path.write_text(path.read_text() + "\n")
    with pytest.raises(ValueError, match="does not match"):
        Backend.load(path, config(2))
    (tmp_path / "g.g2o.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="not a"):
        Backend.load(path, config(2))
    with pytest.raises(ValueError, match="cannot read"):
        Backend.load(tmp_path / "nothing.g2o", config(2))


# ----------------------------------------------------------------------------- small parts
def test_interval_covariance_fold_batches_are_exact():
    rng = np.random.default_rng(9)
    ic = IntervalCovariance(2, "delta", np.eye(3), 1e-6)
    rels, covs = [], []
    pose = np.zeros(3)
    for _ in range(700):  # crosses several fold batches
        pose = se2.compose(pose, [0.01, 0.0, 0.002])
        c = random_spd(rng, 3, 1e-6)
        ic.add_delta(pose, c)
        rels.append(pose)
        covs.append(c)
    got, defaulted = ic.covariance(pose)
    expected = sum(propagate_covariance(c, group(2).adjoint(se2.between(pose, r)))
                   for r, c in zip(rels, covs, strict=True))
    assert not defaulted
    np.testing.assert_allclose(got, expected, rtol=1e-10)


def test_reset_keeps_config_and_counters():
    b = Backend(config(2))
    feed(b, curvy_trajectory(30, 2))
    received = b.counters["odometry_received"]
    b.reset()
    assert b.num_keyframes == 0 and b.graph.num_poses == 0 and b.corrected_pose() is None
    assert b.counters["odometry_received"] == received
    assert b.add_odometry(T0, pose_to_pose7(np.zeros(3), 2), to_cov6(small_cov(2), 2)).keyframe \
        == 0


# ----------------------------------------------------------------------------- robustness
def test_solver_config_carries_the_kernels():
    cfg = BackendConfig(loop_closure_kernel="cauchy", loop_closure_kernel_width=2.5,
                        odometry_kernel="huber", odometry_kernel_width=3.0)
    kernels = Backend(cfg).solver_config().kernels
    assert (kernels.loop_closure.name, kernels.loop_closure.width) == ("cauchy", 2.5)
    assert (kernels.odometry.name, kernels.odometry.width) == ("huber", 3.0)
    default = Backend(BackendConfig()).solver_config().kernels
    assert default.loop_closure.name == BackendConfig().loop_closure_kernel == "dcs"
    assert default.odometry.name == "none"


def run_with_closures(dim, extra=(), n=160, **kw):
    """simulated_run through a back-end (every message a keyframe), optimizing as it goes.

    ``extra``: more closures ``(i, j, z)``; returns the back-end and the stream's closures.
    """
    odom, _, loops, odo_cov, loop_cov = simulated_run(dim, n=n)
    b = Backend(config(dim, keyframe_distance=0.0, keyframe_angle=0.0, **kw))
    at: dict[int, list] = {}
    for i, j, z in list(loops) + list(extra):
        at.setdefault(j, []).append((i, z))
    for m in range(n):
        b.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), to_cov6(odo_cov, dim))
        for i, z in at.get(m, []):
            b.add_loop_closure(T0 + i * DT, T0 + m * DT, pose_to_pose7(z, dim),
                               to_cov6(loop_cov, dim))
        if m % 20 == 19:
            b.optimize_now()
    b.optimize_now()
    return b, odom


def wrong_closure(dim, i=30, j=140):
    """A closure claiming the robot at t_j is 3 m beside and turned from where it was at t_i."""
    if dim == 2:
        return i, j, np.array([3.0, -2.0, 2.0])
    return i, j, np.concatenate([[3.0, -2.0, 0.5], se3.from_rotation_vector([0.3, 0.0, 2.0])])


@pytest.mark.parametrize("dim", DIMS)
def test_defaults_keep_a_wrong_closure_from_wrecking_the_map(dim, caplog):
    clean, _ = run_with_closures(dim)
    with caplog.at_level(logging.WARNING, logger="graph_slam_backend.backend.facade"):
        dirty, _ = run_with_closures(dim, extra=[wrong_closure(dim)])
    assert clean.counters["closures_rejected_inconsistent"] == 0
    assert dirty.counters["closures_rejected_inconsistent"] == 1
    assert dirty.counters["closures_accepted"] == clean.counters["closures_accepted"]
    assert dirty.loop_closure_stamps() == clean.loop_closure_stamps()
    np.testing.assert_allclose(dirty.keyframe_poses()[:, :2], clean.keyframe_poses()[:, :2],
                               atol=1e-4)
    # the log names the two stamps; the markers show it as rejected
    from graph_slam_backend.backend.odometry_history import format_stamp

    stamps = f"{format_stamp(T0 + 30 * DT)} -> {format_stamp(T0 + 140 * DT)}"
    assert any(f"(inconsistent): {stamps}" in r.getMessage()
               for r in caplog.records)
    assert dirty.graph_segments().rejected.shape \
        == (dirty.counters["closures_rejected_inconsistent"], 2, 3)
    assert (30, 140, "inconsistent") in dirty.rejected_closures()
    assert (T0 + 30 * DT, T0 + 140 * DT) not in dirty.loop_closure_stamps().values()
    # without kernel and gate the same closure bends the map by decimetres or more
    lsq, _ = run_with_closures(dim, extra=[wrong_closure(dim)], loop_closure_kernel="none",
                               loop_closure_max_error=0.0)
    assert np.abs(lsq.keyframe_poses()[:, :2] - clean.keyframe_poses()[:, :2]).max() > 0.1


# Both optimizers end at the optimum without the closure: batch repeats the reference run,
# the incremental one reaches it by its own Gauss-Newton path (to the solver's tolerance).
OPTIMIZER_ATOL = {"batch": 1e-9, "incremental": 1e-6}


@pytest.mark.parametrize("optimizer", ["batch", "incremental"])
@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("kernel", ["none", "dcs"])
def test_gate_removes_a_contradicting_closure_and_keeps_the_estimate_without_it(dim, kernel,
                                                                               optimizer):
    b, odom = backend_with_loop(dim)
    b.apply_config(b.config.replace(loop_closure_kernel=kernel, optimizer=optimizer))
    assert b.optimize_now().accepted
    start = b.keyframe_poses()
    without = b.graph.copy()
    edges_before = b.graph.num_edges
    rejected_before = b.counters["closures_rejected_inconsistent"]
    i, j, z = wrong_closure(dim, 40, 190)
    out = b.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                             to_cov6(small_cov(dim, 0.05, 0.01), dim))
    assert out.accepted and b.needs_optimization
    summary = b.optimize_now()
    assert summary.accepted and summary.closures_rejected == 1
    assert b.counters["closures_rejected_inconsistent"] == rejected_before + 1
    assert b.graph.num_edges == edges_before and not b.needs_optimization
    np.testing.assert_array_equal(b.graph.edge_i, without.edge_i)
    np.testing.assert_array_equal(b.graph.measurements, without.measurements)
    # the estimate is the optimization of the graph without it, from the pre-run estimate
    without.set_poses(start)
    expected = optimize(without, b.solver_config()).poses
    np.testing.assert_allclose(b.keyframe_poses(), expected, atol=OPTIMIZER_ATOL[optimizer])
    # the bookkeeping that refers to edges follows the renumbering
    kf_edges = b._keyframes.edge_into.view()[1:]
    assert (b.graph.edge_kind[kf_edges] == EdgeKind.ODOMETRY).all()
    np.testing.assert_array_equal(b.graph.edge_j[kf_edges], np.arange(1, b.num_keyframes))
    for edge, (ti, _) in b.loop_closure_stamps().items():
        assert b.graph.edge_kind[edge] == EdgeKind.LOOP_CLOSURE
        assert b.graph.edge_i[edge] == b._keyframes.nearest(ti)
    assert b.corrected_pose() is not None


@pytest.mark.parametrize("dim", DIMS)
def test_gate_passes_consistent_closures(dim):
    b, _ = backend_with_loop(dim)  # all closures at once, before the first optimization
    summary = b.optimize_now()
    assert summary.accepted and summary.closures_rejected == 0
    assert b.counters["closures_rejected_inconsistent"] == 0
    assert len(b.loop_closure_stamps()) == b.counters["closures_accepted"] > 5
    # closures already verified are not checked again
    snapshot = b.prepare_optimization()
    assert snapshot.new_closures.size == 0


def big_loop(dim, n_loop=240, laps=1.5, seed=3):
    """One long loop with realistic drift, then closures back to the start of the loop."""
    rng = np.random.default_rng(seed)
    n = int(n_loop * laps)
    t = np.arange(n) * 2 * np.pi / n_loop
    if dim == 2:
        truth = np.stack([8 * np.sin(t), 8 * (1 - np.cos(t)), se2.wrap_angle(t)], -1)
    else:
        pos = np.stack([8 * np.sin(t), 8 * (1 - np.cos(t)), 0.3 * np.sin(0.5 * t)], -1)
        truth = np.concatenate([pos, se3.from_rotation_vector(
            np.stack([0.05 * np.sin(t), 0.05 * np.cos(t), t], -1))], -1)
    odo_cov = small_cov(dim, 0.01, 0.003)
    loop_cov = small_cov(dim, 0.03, 0.01)
    d = d_of(dim)
    odom = [truth[0]]
    for m in range(1, n):
        inc = right_perturb(between(truth[m - 1], truth[m], dim),
                            rng.multivariate_normal(np.zeros(d), odo_cov), dim)
        odom.append(compose(odom[-1], inc, dim))
    loops = [(j - n_loop, j, right_perturb(between(truth[j - n_loop], truth[j], dim),
                                           rng.multivariate_normal(np.zeros(d), loop_cov), dim))
             for j in range(n_loop, n, 6)]
    return truth, np.array(odom), loops, odo_cov, loop_cov


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("setting", ["defaults", "kernel_alone"])
def test_gate_keeps_the_closures_of_a_big_loop(dim, setting):
    """The first closures after a long loop are far off in their own metric (drift): the
    default kernel follows them (or the innovation test keeps them), the gate keeps them,
    and the map matches least squares."""
    truth, odom, loops, odo_cov, loop_cov = big_loop(dim)
    results = {}
    chosen = {"defaults": {}, "kernel_alone": {"loop_closure_verify": False}}[setting]
    for name, kw in {"verify": chosen, "lsq": {"loop_closure_kernel": "none",
                                               "loop_closure_max_error": 0.0}}.items():
        b = Backend(config(dim, **kw))
        at = {j: (i, z) for i, j, z in loops}
        for m in range(odom.shape[0]):
            b.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), to_cov6(odo_cov, dim))
            if m in at:
                i, z = at[m]
                assert b.add_loop_closure(T0 + i * DT, T0 + m * DT, pose_to_pose7(z, dim),
                                          to_cov6(loop_cov, dim)).accepted
            if m % 20 == 19:
                b.optimize_now()
        b.optimize_now()
        results[name] = b
    b = results["verify"]
    assert b.counters["closures_rejected_inconsistent"] == 0
    assert len(b.loop_closure_stamps()) == len(loops)
    idx = (b.keyframe_stamps() - T0) // DT
    err = b.keyframe_poses()[:, :2] - truth[idx, :2]
    ref = results["lsq"].keyframe_poses()[:, :2] - truth[idx, :2]
    assert np.sqrt((err**2).sum(1).mean()) < 1.5 * np.sqrt((ref**2).sum(1).mean()) + 0.02


@pytest.mark.parametrize("dim", DIMS)
def test_gate_on_a_result_not_from_run_optimization(dim, caplog):
    """A plain solver result that contradicts a new closure: closure removed, estimate kept,
    the graph marked changed so the next optimization runs without it."""
    b, _ = backend_with_loop(dim)
    b.config = b.config.replace(loop_closure_kernel="none")
    b.optimize_now()
    i, j, z = wrong_closure(dim, 40, 190)
    b.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                       to_cov6(small_cov(dim, 0.05, 0.01), dim))
    before = b.keyframe_poses()
    snapshot = b.prepare_optimization()
    result = optimize(snapshot.graph, snapshot.solver_config)  # no gate
    with caplog.at_level(logging.WARNING, logger="graph_slam_backend.backend.facade"):
        summary = b.apply_optimization(snapshot, result)
    assert not summary.accepted and summary.status == "inconsistent"
    assert summary.closures_rejected == 1 and "contradict" in summary.message
    np.testing.assert_array_equal(b.keyframe_poses(), before)
    assert b.graph.num_edges == snapshot.graph.num_edges - 1 and b.needs_optimization
    assert b.counters["closures_rejected_inconsistent"] == 1
    assert b.optimize_now().accepted


@pytest.mark.parametrize("dim", DIMS)
def test_snapshot_from_before_a_removal_is_stale(dim):
    b, _ = backend_with_loop(dim)
    b.optimize_now()
    i, j, z = wrong_closure(dim, 40, 190)
    b.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                       to_cov6(small_cov(dim, 0.05, 0.01), dim))
    first, second = b.prepare_optimization(), b.prepare_optimization()
    r1, r2 = run_optimization(first), run_optimization(second)
    assert r1.rejected_edges.size == 1
    assert b.apply_optimization(first, r1).accepted
    assert b.apply_optimization(second, r2).status == "stale"


def test_gate_disabled_keeps_every_closure():
    b, _ = run_with_closures(2, extra=[wrong_closure(2)], loop_closure_max_error=0.0)
    assert b.counters["closures_rejected_inconsistent"] == 0
    assert (T0 + 30 * DT, T0 + 140 * DT) in b.loop_closure_stamps().values()


@pytest.mark.parametrize("dim", DIMS)
def test_save_load_keeps_closure_stamps_and_gate_state(dim, tmp_path):
    b, _ = backend_with_loop(dim)
    b.optimize_now()
    i, j, z = wrong_closure(dim, 40, 190)
    b.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                       to_cov6(small_cov(dim, 0.05, 0.01), dim))
    path = tmp_path / "g.g2o"
    b.save(path)
    c = Backend.load(path, b.config)
    assert c.loop_closure_stamps() == b.loop_closure_stamps()
    np.testing.assert_array_equal(c.graph.edge_kind, b.graph.edge_kind)
    np.testing.assert_array_equal(c.graph.fixed, b.graph.fixed)
    assert c.add_loop_closure(T0 + i * DT, T0 + j * DT, pose_to_pose7(z, dim),
                              to_cov6(small_cov(dim), dim)).reason == "duplicate"
    assert c.optimize_now().closures_rejected == 1  # still unverified after the resume


# ----------------------------------------------------------------------------- solver faults
@pytest.mark.parametrize("dim", DIMS)
def test_solver_faults_never_replace_the_estimate(dim, monkeypatch):
    b, _ = backend_with_loop(dim)
    b.apply_config(b.config.replace(optimizer="batch"))  # the faults go into snapshot.graph
    b.optimize_now()
    good = graph_state(b)
    failed = b.counters["optimizations_failed"]

    def apply(snapshot, result, status, fragment):
        summary = b.apply_optimization(snapshot, result)
        assert not summary.accepted and summary.status == status, summary
        assert fragment in summary.message, summary.message
        assert_same_state(good, graph_state(b))
        assert b.counters[f"optimization_fault_{status}"] >= 1

    def snapshot_and_result(**changes):
        b._keyframes.version += 1  # as if the graph had changed
        snapshot = b.prepare_optimization()
        base = dict(poses=snapshot.graph.poses.copy(), status="converged", message="ok",
                    iterations=2, chi2_initial=10.0, chi2_final=5.0)
        base.update(changes)
        return snapshot, OptimizationResult(**base)

    # a disconnected component (an odometry edge taken out): singular system for GN
    snapshot = b.prepare_optimization()
    snapshot.graph.remove_edges([int(b._keyframes.edge_into.view()[5])])
    gn = SolverConfig(algorithm="gn", max_iterations=5, initialization="none")  # no kernel
    result = run_optimization(snapshot, gn)
    assert result.status == "failed"
    apply(snapshot, result, "failed", "not positive definite")
    # an indefinite information matrix injected into the system
    snapshot = b.prepare_optimization()
    info = -1e8 * np.eye(d_of(dim))
    snapshot.graph.add_edges([0], [3], snapshot.graph.measurements[:1], info[None],
                             EdgeKind.LOOP_CLOSURE, check_definite=False)
    # (the solver itself refuses the negative chi2 such a matrix produces)
    apply(snapshot, run_optimization(snapshot, gn), "failed", "not positive semi-definite")
    # non-finite, malformed or diverged results
    snap, res = snapshot_and_result()
    res.poses[3, 0] = np.nan
    apply(snap, res, "invalid", "non-finite")
    snap, res = snapshot_and_result()
    res.poses = res.poses[:-1]
    apply(snap, res, "invalid", "shape")
    snap, res = snapshot_and_result(chi2_final=np.inf)
    apply(snap, res, "invalid", "chi2")
    snap, res = snapshot_and_result(chi2_final=20.0)
    apply(snap, res, "diverged", "rose")
    if dim == 3:
        snap, res = snapshot_and_result()
        res.poses[2, 3:] *= 1.5
        apply(snap, res, "invalid", "quaternion")
    # the solver raising: run_optimization turns it into a failed result

    def boom(*args, **kwargs):
        raise FloatingPointError("overflow in the step")

    monkeypatch.setattr("graph_slam_backend.backend.optimization.cycle.gated_optimize", boom)
    snapshot = b.prepare_optimization()
    result = run_optimization(snapshot)
    assert result.status == "failed"
    apply(snapshot, result, "failed", "FloatingPointError")
    assert b.counters["optimizations_failed"] == failed + 7 + int(dim == 3)
    monkeypatch.undo()
    assert b.optimize_now().accepted  # and the next good result is taken


@pytest.mark.parametrize("verify", [False, True])
def test_strict_dcs_and_the_closures_after_a_long_loop(verify):
    """With phi = 1 DCS ignores the first closures of a long 3D loop: judged by the kernel
    alone the gate removes them; the innovation test (the default) keeps every one."""
    dim = 3
    truth, odom, loops, odo_cov, loop_cov = big_loop(dim)
    b = Backend(config(dim, loop_closure_kernel_width=1.0, optimizer="batch",
                       loop_closure_verify=verify))
    at = {j: (i, z) for i, j, z in loops}
    for m in range(odom.shape[0]):
        b.add_odometry(T0 + m * DT, pose_to_pose7(odom[m], dim), to_cov6(odo_cov, dim))
        if m in at:
            i, z = at[m]
            b.add_loop_closure(T0 + i * DT, T0 + m * DT, pose_to_pose7(z, dim),
                               to_cov6(loop_cov, dim))
        if m % 20 == 19:
            b.optimize_now()
    rejected = b.counters["closures_rejected_inconsistent"]
    if verify:
        assert rejected == 0 and len(b.loop_closure_stamps()) == len(loops)
    else:
        assert rejected >= len(loops) // 4


@pytest.mark.parametrize("dim", DIMS)
def test_statuses_are_string_enums_and_the_graph_property_is_complete(dim):
    """Statuses compare equal to their strings; ``graph`` holds every keyframe made."""
    b = Backend(config(dim))
    truth = curvy_trajectory(200, dim)
    cov = to_cov6(np.eye(3 if dim == 2 else 6) * 1e-4, dim)
    for m in range(200):
        assert b.add_odometry(T0 + m * DT, pose_to_pose7(truth[m], dim), cov).accepted
    assert b.graph.num_poses == b.num_keyframes == b.keyframe_poses().shape[0]
    assert b.graph is b.graph
    z = pose_to_pose7(group(dim).between(truth[10], truth[190]), dim)
    out = b.add_loop_closure(T0 + 10 * DT, T0 + 190 * DT, z, cov)
    assert out.status is ClosureStatus.ACCEPTED and out.status == "accepted"
    queued = b.add_loop_closure(T0 + 20 * DT, T0 + 201 * DT, z, cov)
    assert queued.status is ClosureStatus.QUEUED and queued.status == "queued"
    summary = b.optimize_now()
    assert summary.status == OptimizationStatus.CONVERGED == "converged"
    assert f"{summary.status}" == "converged"
    stale = b.prepare_optimization()
    b.reset()
    assert b.apply_optimization(stale, run_optimization(stale)).status == "stale"
