"""ROS-free: 3D odometry fed to the 2D back-end is warned about once and counted; the
session's per-message corrected poses (what the node publishes on ``corrected_pose``)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.odometry.planar_motion import PlanarMotionWatch, tilt_between
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import Session, SessionConfig
from msg_adapters import parse_frame_id_stamp

T0_NS = 1_000_000_000_000
DT_NS = 25_000_000  # 40 Hz
COV = np.diag([1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5])


def quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """``(qx, qy, qz, qw)`` of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy]


def session(mode: str = "2d", **config: object) -> Session:
    return Session(Backend(BackendConfig(mode=mode, **config)), parse_frame_id_stamp,
                   SessionConfig(pose_per_message=True))


def feed(s: Session, poses: list[list[float]]) -> None:
    for k, pose in enumerate(poses):
        assert s.odometry(T0_NS + k * DT_NS, pose, COV).accepted


def test_tilt_between_ignores_yaw_and_measures_roll_pitch() -> None:
    assert tilt_between(quaternion(0, 0, 0), quaternion(0, 0, 2.5)) == pytest.approx(0, abs=1e-7)
    assert tilt_between(quaternion(0, 0, 1.0), quaternion(0.3, 0, 1.0)) == pytest.approx(0.3)
    assert tilt_between(quaternion(0, 0.2, 0), quaternion(0, 0.2, -1.0)) == pytest.approx(
        0, abs=1e-7)  # a constant mounting tilt is not motion


def test_planar_motion_in_2d_is_silent(caplog: pytest.LogCaptureFixture) -> None:
    s = session()
    with caplog.at_level(logging.WARNING):
        feed(s, [[0.1 * k, 0.0, 1.5, *quaternion(0.05, -0.05, 0.1 * k)] for k in range(50)])
    assert s.counters()["odometry_out_of_plane"] == 0
    assert "leaves the plane" not in caplog.text


@pytest.mark.parametrize("what", ["z", "tilt"])
def test_3d_motion_in_2d_warns_once_and_counts(what: str,
                                               caplog: pytest.LogCaptureFixture) -> None:
    s = session()
    # a ramp: from message 10 on, 0.05 m up (or 0.02 rad of pitch) per message
    rise = [max(0, k - 10) for k in range(40)]
    if what == "z":
        poses = [[0.1 * k, 0.0, 0.05 * r, 0, 0, 0, 1] for k, r in enumerate(rise)]
        over = sum(0.05 * r > 0.2 for r in rise)
    else:
        poses = [[0.1 * k, 0.0, 0.0, *quaternion(0, 0.02 * r, 0)] for k, r in enumerate(rise)]
        over = sum(0.02 * r > 0.15 for r in rise)
    with caplog.at_level(logging.WARNING):
        feed(s, poses)
    warnings = [r for r in caplog.records if "leaves the plane" in r.getMessage()]
    assert len(warnings) == 1, caplog.text
    assert "mode 3d" in warnings[0].getMessage()
    assert s.counters()["odometry_out_of_plane"] == over > 0


def test_3d_mode_does_not_watch_the_plane() -> None:
    s = session("3d")
    feed(s, [[0.1 * k, 0.0, 0.5 * k, 0, 0, 0, 1] for k in range(20)])
    assert s.counters()["odometry_out_of_plane"] == 0


def test_watch_tolerances_and_restart() -> None:
    watch = PlanarMotionWatch(0.2, math.inf)
    assert not watch.add(0, [0, 0, 5.0, 0, 0, 0, 1])  # the reference: any height
    assert not watch.add(1, [0, 0, 5.1, *quaternion(1.0, 0, 0)])  # tilt check disabled
    assert watch.add(2, [0, 0, 5.3, 0, 0, 0, 1])
    watch.restart()
    assert not watch.add(3, [0, 0, 9.0, 0, 0, 0, 1])
    assert watch.out_of_plane == 1


def test_one_corrected_pose_per_odometry_message() -> None:
    """Each accepted message yields one pose at its stamp, across optimizations."""
    s = session(keyframe_distance=0.2)
    stamps = []
    for k in range(120):
        stamp = T0_NS + k * DT_NS
        s.odometry(stamp, [0.05 * k, 0.0, 0.0, 0, 0, 0, 1], COV)
        stamps.append(stamp)
        if k % 30 == 29:
            s.tick(stamp)
            assert s.optimize_now() is not None
    poses = s.take_outputs(T0_NS).poses
    assert [p.stamp_ns for p in poses] == stamps
    assert all(np.isfinite(p.pose).all() and p.covariance.shape == (6, 6) for p in poses)
    assert s.take_outputs(T0_NS).poses == ()
    assert s.counters()["corrected_pose_dropped"] == 0


def test_corrected_pose_max_rate_decimates_on_stamps() -> None:
    s = session(corrected_pose_max_rate=10.0)  # 40 Hz in: every 4th message
    feed(s, [[0.01 * k, 0.0, 0.0, 0, 0, 0, 1] for k in range(40)])
    stamps = [p.stamp_ns for p in s.take_outputs().poses]
    assert stamps == [T0_NS + k * DT_NS for k in range(0, 40, 4)]


def test_per_message_poses_do_not_hold_back_the_coalesced_outputs() -> None:
    """Poses alone are taken at once; the path waits for its coalescing interval."""
    s = session(keyframe_distance=0.0)
    s.odometry(T0_NS, [0, 0, 0, 0, 0, 0, 1], COV)
    first = s.take_outputs(0)
    assert first.graph and not first.pose and len(first.poses) == 1
    s.published(0)
    s.odometry(T0_NS + DT_NS, [0.1, 0, 0, 0, 0, 0, 1], COV)
    assert s.wait_ns(1) == 0  # the pose is due now
    early = s.take_outputs(1)
    assert not early.graph and len(early.poses) == 1
    assert s.pending.graph and s.wait_ns(2) > 0
    late = s.take_outputs(10**9)
    assert late.graph and late.poses == ()


def _drive(length_m: float, climb_m: float, n: int) -> np.ndarray:
    """``(n, 7)`` poses along x over ``length_m``, z rising ``climb_m`` in all, level."""
    s = np.linspace(0.0, length_m, n)
    q = np.tile(quaternion(0.0, 0.0, 0.0), (n, 1))
    return np.column_stack([s, 0.05 * np.sin(s / 7.0), climb_m * s / length_m, q])


@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize("case", ["lidar_drift", "ramp"])
def test_z_is_judged_against_the_distance_travelled(case: str, batched: bool,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    """0.3 m of z drift over 150 m (lidar odometry on a wheeled base) is planar; a ramp that
    climbs 1 m in 10 m is not, and is warned about within its first metres."""
    poses = _drive(150.0, 0.3, 3000) if case == "lidar_drift" else _drive(10.0, 1.0, 200)
    cfg = BackendConfig(mode="2d")
    watch = PlanarMotionWatch(cfg.planar_z_tolerance, cfg.planar_tilt_tolerance,
                              cfg.planar_z_drift)
    stamps = T0_NS + DT_NS * np.arange(poses.shape[0])
    with caplog.at_level(logging.WARNING):
        if batched:
            for start in range(0, poses.shape[0], 64):
                watch.add_run(stamps[start:start + 64], poses[start:start + 64],
                              [True] * poses[start:start + 64].shape[0])
        else:
            for t, pose in zip(stamps.tolist(), poses, strict=True):
                watch.add(t, pose)
    if case == "lidar_drift":
        assert watch.out_of_plane == 0 and "leaves the plane" not in caplog.text
        return
    first = int(np.argmax(np.abs(poses[:, 2]) > cfg.planar_z_tolerance
                          + cfg.planar_z_drift * np.abs(poses[:, 0])))
    assert watch.out_of_plane == poses.shape[0] - first
    assert poses[first, 0] < 3.0  # within the ramp's first three metres
    assert caplog.text.count("leaves the plane") == 1 and "planar_z_drift" in caplog.text
