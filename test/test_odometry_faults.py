"""Clock and odometry faults: stamp jumps, teleports, spikes, conflicts, trajectory segments."""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.backend import Backend
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.params.config import BackendConfig

T0 = 1_000_000_000_000  # 1000 s
DT = 100_000_000  # 0.1 s
HOURS_3 = 3 * 3600 * 10**9
STEP = 0.3  # m per message: 3 m/s, a keyframe every other message


def pose7(x: float, y: float = 0.0, dim: int = 2) -> np.ndarray:
    """A pose7 at ``(x, y)``, heading along x."""
    return np.array([x, y, 0.0, 0.0, 0.0, 0.0, 1.0])


def cov6() -> np.ndarray:
    """A small delta covariance."""
    return np.diag([1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5])


def backend(dim: int = 2) -> Backend:
    """A back-end with defaults."""
    return Backend(BackendConfig(mode=f"{dim}d"))


def drive(b: Backend, ks, offset=(0.0, 0.0), stamp0: int = T0):
    """Send messages ``k`` at ``stamp0 + k DT``, position ``k STEP`` plus ``offset``."""
    return [b.add_odometry(stamp0 + k * DT, pose7(k * STEP + offset[0], offset[1]), cov6())
            for k in ks]


def kinds(b: Backend) -> list[int]:
    """The edge kinds of the graph."""
    return b.graph.edge_kind.tolist()


#: One bad message after the first ``n`` (stamp and x shift): the counter it is dropped under.
LONE_FAULTS = {
    "future_stamp": (HOURS_3, 0.0, "odometry_rejected_stamp_jump"),
    "spike": (0, 1e5, "odometry_rejected_teleport"),
}


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("fault", "n"), [("future_stamp", 20), ("spike", 30)])
def test_a_lone_fault_is_held_then_dropped_and_counted(dim, fault, n):
    """One message stamped 3 h ahead, or 100 km away: held, then dropped, no segment."""
    stamp_shift, x_shift, counter = LONE_FAULTS[fault]
    b = backend(dim)
    drive(b, range(n))
    poses = b.keyframe_poses()
    out = b.add_odometry(T0 + n * DT + stamp_shift, pose7(n * STEP + x_shift), cov6())
    assert not out.accepted and out.reason == "held"
    assert b.last_odometry_stamp == T0 + (n - 1) * DT
    np.testing.assert_array_equal(b.keyframe_poses(), poses)
    # the next messages go on from the last trusted one (the spike took message n's place)
    outs = drive(b, range(n + (fault == "spike"), 2 * n))
    assert all(o.accepted for o in outs)
    c = b.counters
    assert c[counter] == 1
    assert c.get("odometry_rejected_out_of_order", 0) == 0
    assert c.get("odometry_segments", 0) == 0
    assert b.last_odometry_stamp == T0 + (2 * n - 1) * DT
    assert set(kinds(b)) == {EdgeKind.ODOMETRY}
    np.testing.assert_allclose(b.keyframe_poses()[-1, 0], b._keyframes.odometry.view()[-1, 0])


def test_confirmed_forward_jump_is_a_gap_not_a_segment():
    b = backend()
    drive(b, range(10))
    outs = drive(b, range(10, 20), stamp0=T0 + HOURS_3)
    assert [o.reason for o in outs[:3]] == ["held"] * 3
    assert all(o.accepted for o in outs[3:])
    assert b.last_odometry_stamp == T0 + HOURS_3 + 19 * DT
    assert b.counters.get("odometry_segments", 0) == 0
    assert b.counters.get("odometry_rejected_stamp_jump", 0) == 0
    assert set(kinds(b)) == {EdgeKind.ODOMETRY}


@pytest.mark.parametrize("dim", [2, 3])
def test_clock_reset_starts_a_segment_in_a_new_epoch(dim, tmp_path):
    b = backend(dim)
    drive(b, range(30))
    n_before = b.num_keyframes
    before = b.keyframe_poses()
    outs = drive(b, range(30, 60), stamp0=10**9 - 30 * DT)  # the clock starts again at 1 s
    assert [o.reason for o in outs[:3]] == ["held"] * 3
    assert outs[3].accepted and all(o.accepted for o in outs[4:])
    c = b.counters
    assert c["odometry_segments"] == c["odometry_segments_clock_reset"] == 1
    assert c.get("odometry_rejected_out_of_order", 0) == 0
    graph = b.graph
    link = np.flatnonzero(graph.edge_kind == EdgeKind.SEGMENT_LINK)
    assert link.size == 1 and graph.edge_j[link[0]] == n_before
    np.testing.assert_allclose(b.keyframe_poses()[:n_before], before)
    # the path continues: the segment starts at the last trusted pose, then odometry
    x = b.keyframe_poses()[:, 0]
    assert np.all(np.diff(x) > 0)
    last_keyframe = round(b._keyframes.odometry.view()[-1, 0] / STEP)
    np.testing.assert_allclose(x[-1], (last_keyframe - 1) * STEP, atol=1e-6)  # one step lost
    assert b.optimize_now().status in ("converged", "max_iterations")
    np.testing.assert_allclose(b.keyframe_poses()[:, 0][-1], (last_keyframe - 1) * STEP,
                               atol=1e-3)
    # stamps are looked up in their epoch
    stamps = b.keyframe_stamps()
    assert b._keyframes.nearest(int(stamps[-1])) == b.num_keyframes - 1
    assert b._keyframes.nearest(int(stamps[n_before - 1])) == n_before - 1
    # save / load keeps the segment and the epoch; the odometry goes on
    b.save(tmp_path / "g.g2o")
    r = Backend.load(tmp_path / "g.g2o", BackendConfig(mode=f"{dim}d"))
    assert kinds(r) == kinds(b)
    assert r._keyframes.segment_starts == [n_before]
    assert r._keyframes.nearest(int(stamps[-1])) == r.num_keyframes - 1
    assert all(o.accepted for o in drive(r, range(60, 70), stamp0=10**9 - 30 * DT))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("jump", [5.0, 50.0])
def test_persistent_teleport_starts_a_segment_not_chained_through(dim, jump):
    b = backend(dim)
    drive(b, range(30))
    n_before = b.num_keyframes
    outs = drive(b, range(30, 60), offset=(jump, 0.0))
    assert [o.reason for o in outs[:3]] == ["held"] * 3
    assert all(o.accepted for o in outs[3:])
    assert b.counters["odometry_segments_teleport"] == 1
    assert b.counters.get("odometry_rejected_teleport", 0) == 0
    graph = b.graph
    link = np.flatnonzero(graph.edge_kind == EdgeKind.SEGMENT_LINK)
    assert link.size == 1 and graph.edge_j[link[0]] == n_before
    # the jump is not in the map: the segment starts at the last trusted pose
    x = b.keyframe_poses()[:, 0]
    assert np.all(np.diff(x) < 1.0)
    last_keyframe = round(b._keyframes.odometry.view()[-1, 0] / STEP - jump / STEP)
    np.testing.assert_allclose(x[-1], (last_keyframe - 1) * STEP, atol=1e-6)  # one step lost
    b.optimize_now()
    assert np.all(np.diff(b.keyframe_poses()[:, 0]) < 1.0)


def test_duplicate_stamp_conflict_keeps_the_first():
    b = backend()
    drive(b, range(10))
    same = b.add_odometry(T0 + 9 * DT, pose7(9 * STEP), cov6())
    other = b.add_odometry(T0 + 9 * DT, pose7(9 * STEP + 0.2), cov6())
    assert same.reason == "duplicate_stamp" and same.detail is None
    assert other.reason == "duplicate_stamp" and other.detail == "duplicate_stamp_conflict"
    c = b.counters
    assert c["odometry_rejected_duplicate_stamp"] == 2
    assert c["odometry_duplicate_stamp_conflict"] == 1
    np.testing.assert_allclose(b._intake.last_pose[0], 9 * STEP)


def test_small_step_back_is_still_out_of_order():
    b = backend()
    drive(b, range(10))
    out = b.add_odometry(T0 + 5 * DT, pose7(5 * STEP), cov6())
    assert out.reason == "out_of_order"


def test_closure_between_segments_aligns_them():
    """A loop closure across a teleport segment moves the new segment, the link gives way."""
    b = Backend(BackendConfig(mode="2d", keyframe_distance=0.0))
    drive(b, range(20))
    drive(b, range(20, 40), offset=(5.0, 0.0))  # segment, but the robot really went on
    assert b.counters["odometry_segments_teleport"] == 1
    g = group(2)
    # truth: message k at k * STEP; closure 5 -> 35 says x differs by 30 steps
    z = np.array([30 * STEP, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    out = b.add_loop_closure(T0 + 5 * DT, T0 + 35 * DT, z, cov6() * 1e-2)
    assert out.accepted
    b.optimize_now()
    stamps = b.keyframe_stamps()
    k35 = int(np.flatnonzero(stamps == T0 + 35 * DT)[0])
    k5 = int(np.flatnonzero(stamps == T0 + 5 * DT)[0])
    rel = g.between(b.keyframe_poses()[k5], b.keyframe_poses()[k35])
    np.testing.assert_allclose(rel[0], 30 * STEP, atol=1e-3)


def _turning_drive(b: Backend, dim: int) -> None:
    """3 s straight at 1 m/s, a 90 degree turn on the spot at 1.6 rad/s, 3 s straight,
    10 Hz, with a gyro-grade covariance per message (rotation sigma 3e-4 rad): the turn's
    first step is about 500 sigmas, over 4 times the straight steps'."""
    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7])
    yaw, x, y, k = 0.0, 0.0, 0.0, 0
    plan = [(0.1, 0.0)] * 30 + [(0.0, 0.16)] * 10 + [(0.1, 0.0)] * 30
    for forward, turn in plan:
        yaw += turn
        x, y = x + forward * np.cos(yaw), y + forward * np.sin(yaw)
        q = [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
        b.add_odometry(T0 + k * DT, np.array([x, y, 0.0, *q]), cov)
        k += 1


@pytest.mark.parametrize("dim", [2, 3])
def test_turn_on_the_spot_under_a_tight_covariance_is_motion_not_a_teleport(dim):
    """The turn's first step is held by the covariance test; the steps after it are as
    many sigmas, so it is taken as it came: the same graph as without the test."""
    b = backend(dim)
    _turning_drive(b, dim)
    assert b.counters["odometry_held"] >= 1
    assert b.counters["odometry_motion_onsets"] >= 1
    assert b.counters.get("odometry_segments", 0) == 0
    assert b.counters.get("odometry_rejected_teleport", 0) == 0
    free = Backend(BackendConfig(mode=f"{dim}d", max_step_mahalanobis=float("inf")))
    _turning_drive(free, dim)
    assert set(kinds(b)) == {EdgeKind.ODOMETRY}
    np.testing.assert_array_equal(b.keyframe_poses(), free.keyframe_poses())
    np.testing.assert_array_equal(b.graph.information, free.graph.information)


@pytest.mark.parametrize("dim", [2, 3])
def test_jump_at_a_low_rate_caught_by_the_covariance_alone_still_starts_a_segment(dim):
    """1 Hz odometry at 0.3 m/s, then a persistent 5 m jump (5 m/s: within the speed
    limits): the jump stands out from the steps after it too, so it is a segment."""
    b = backend(dim)
    second = 10 * DT
    outs = [b.add_odometry(T0 + k * second, pose7(k * STEP), cov6()) for k in range(20)]
    outs += [b.add_odometry(T0 + k * second, pose7(k * STEP + 5.0), cov6())
             for k in range(20, 30)]
    assert [o.reason for o in outs[20:23]] == ["held"] * 3
    assert b.counters["odometry_segments_teleport"] == 1
    assert b.counters.get("odometry_motion_onsets", 0) == 0
