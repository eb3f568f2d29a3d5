"""Loop closures to any place visited before, and no interpolation across odometry gaps.

The odometry history keeps the whole run by default (``odometry_history_seconds`` = .inf,
``odometry_history_size`` = 0), so a closure far older than the former 120 s horizon, at a
stamp between two messages, is re-anchored exactly; a stamp inside a gap longer than
``max_interpolation_gap`` (or across a trajectory break) is rejected ``in_gap`` and changes
nothing; the storage of one hour of 50 Hz 3D odometry stays far below 50 MB.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from trajectories import linear_trajectory

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.odometry_history import (
    OdometryHistory,
    StampOutOfRange,
    format_stamp,
)
from graph_slam_backend.geometry import group, pose_to_pose7, se3
from graph_slam_backend.params.config import BackendConfig, ConfigError

DIMS = (2, 3)
T0 = 1_700_000_000_000_000_000  # a realistic epoch stamp in ns
DT = 50_000_000  # 20 Hz
SUB = 4  # truth known at quarter message periods
LOGGER = "graph_slam_backend.backend.facade"


def cov6(dim: int, sigma_t: float = 0.01, sigma_r: float = 0.005) -> np.ndarray:
    """A diagonal ROS 6x6 covariance."""
    return np.diag([sigma_t**2] * 3 + [sigma_r**2] * 3)


def fed_backend(dim: int, seconds: float, skip: range = range(0), **overrides) -> tuple:
    """A back-end fed ``seconds`` of exact odometry at 20 Hz, without the messages ``skip``.

    Returns the back-end and the truth at quarter message periods (index ``SUB * k`` is
    message ``k``, at ``T0 + k * DT``).
    """
    n = int(seconds * 1e9 / DT) + 1
    fine = linear_trajectory(SUB * (n - 1) + 1, dim, DT / SUB / 1e9 / 2)  # at half speed
    b = Backend(BackendConfig(mode="2d" if dim == 2 else "3d", **overrides))
    c = cov6(dim)
    for k in range(n):
        if k not in skip:
            assert b.add_odometry(T0 + k * DT, pose_to_pose7(fine[SUB * k], dim), c).accepted
    return b, fine


def closure(b: Backend, fine: np.ndarray, i: int, j: int):
    """Add the exact closure between quarter-period indices ``i`` < ``j``."""
    g = group(b.dim)
    z = pose_to_pose7(g.between(fine[i], fine[j]), b.dim)
    return b.add_loop_closure(T0 + i * DT // SUB, T0 + j * DT // SUB, z, cov6(b.dim, 0.05, 0.02))


def assert_exact_reanchoring(b: Backend, out) -> None:
    """Odometry is exact, so the re-anchored edge must be ``between(O_k, O_l)``."""
    g = group(b.dim)
    k, l_ = out.keyframes
    odom = b.keyframe_odometry_poses()
    error = g.between(g.between(odom[k], odom[l_]), b.graph.measurements[out.edge])
    if b.dim == 3:
        error = np.concatenate([error[:3], se3.to_rotation_vector(error[3:])])
    np.testing.assert_allclose(error, 0.0, atol=1e-9)


def snapshot(b: Backend) -> tuple:
    """Everything a rejected closure must leave unchanged (graph, estimate, queue)."""
    g = b.graph
    return (g.num_poses, g.num_edges, g.poses.copy(), g.measurements.copy(),
            g.information.copy(), b.keyframe_stamps(), b.map_to_odom(), b.pending_closures)


def assert_unchanged(before: tuple, after: tuple) -> None:
    """Compare two :func:`snapshot` results exactly."""
    assert before[:2] == after[:2] and before[-1] == after[-1]
    for x, y in zip(before[2:-1], after[2:-1], strict=True):
        np.testing.assert_array_equal(x, y)


# ----------------------------------------------------------------------------- far back
@pytest.mark.parametrize("dim", DIMS)
def test_closures_far_back_between_messages_are_reanchored_exactly(dim):
    b, fine = fed_backend(dim, 400.0)
    kf = set(b.keyframe_stamps().tolist())
    newest = SUB * (400 * 20)
    accepted = 0
    for back_s in (130.0, 250.0, 395.0):  # all far beyond the former 120 s horizon
        i = newest - int(back_s * 20 * SUB) + 1  # a quarter period after a message
        # near the end (2 s before it: its anchor settled), also between messages
        j = newest - 2 - 40 * SUB - 40 * accepted
        assert T0 + i * DT // SUB not in kf and (i % SUB) and (j % SUB)
        out = closure(b, fine, i, j)
        assert out.accepted, out
        assert_exact_reanchoring(b, out)
        accepted += 1
    assert b.counters["closures_accepted"] == accepted
    assert not any(k.startswith("closures_rejected") and v for k, v in b.counters.items())
    b.optimize_now()
    assert b.counters["closures_accepted"] == accepted


@pytest.mark.parametrize("dim", DIMS)
def test_a_configured_cap_rejects_too_old_naming_the_parameter(dim, caplog):
    b, fine = fed_backend(dim, 200.0, odometry_history_seconds=120.0)
    kf = set(b.keyframe_stamps().tolist())
    i = next(i for i in range(SUB * 20 * 10 + 1, SUB * 20 * 70) if T0 + i * DT // SUB not in kf)
    before = snapshot(b)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = closure(b, fine, i, SUB * 20 * 199 + 1)
    assert out.reason == "too_old" and b.counters["closures_rejected_too_old"] == 1
    message = " ".join(r.getMessage() for r in caplog.records)
    assert "odometry_history_seconds (120.0)" in message
    assert format_stamp(T0 + i * DT // SUB) in message and " ns" not in message
    assert_unchanged(before, snapshot(b))


# ----------------------------------------------------------------------------- gaps
@pytest.mark.parametrize("dim", DIMS)
def test_closure_into_a_gap_is_rejected_and_changes_nothing(dim, caplog):
    lost = range(2001, 2024)  # 23 messages lost: a 1.2 s gap from message 2000 to 2024
    b, fine = fed_backend(dim, 200.0, skip=lost)
    b.optimize_now()
    j = SUB * 20 * 190 + 1
    before = snapshot(b)
    for i in (SUB * 2001 + 2, SUB * 2023):  # inside the gap, between and at a lost message
        with caplog.at_level(logging.WARNING, logger=LOGGER):
            out = closure(b, fine, i, j)
        assert out.status == "rejected" and out.reason == "in_gap", out
        assert_unchanged(before, snapshot(b))
    assert b.counters["closures_rejected_in_gap"] == 2
    assert b.counters["closures_received"] == 2 and b.counters["closures_accepted"] == 0
    message = caplog.records[-1].getMessage()
    assert "(in_gap)" in message and "max_interpolation_gap (0.5 s)" in message
    assert format_stamp(T0 + 2000 * DT) in message and format_stamp(T0 + 2024 * DT) in message
    # the newer stamp in the gap is refused the same way
    out = closure(b, fine, SUB * 20 * 10 + 1, SUB * 2010 + 1)
    assert out.reason == "in_gap" and b.counters["closures_rejected_in_gap"] == 3
    # the messages around the gap are exact; just outside it interpolation is fine
    for i in (SUB * 2000, SUB * 2024, SUB * 2024 + 1, SUB * 2000 - 1):
        out = closure(b, fine, i, j)
        assert out.accepted, out
        assert_exact_reanchoring(b, out)


@pytest.mark.parametrize("dim", DIMS)
def test_gap_limit_is_a_parameter(dim):
    b, fine = fed_backend(dim, 60.0, skip=range(501, 524), max_interpolation_gap=2.0)
    out = closure(b, fine, SUB * 510 + 1, SUB * 20 * 59 + 1)
    assert out.accepted, out
    assert_exact_reanchoring(b, out)  # the truth is linear, so even this is exact


def test_config_accepts_unbounded_history_and_refuses_one_message():
    cfg = BackendConfig()
    assert cfg.odometry_history_seconds == float("inf") and cfg.odometry_history_size == 0
    assert cfg.max_interpolation_gap == 0.5
    with pytest.raises(ConfigError, match="odometry_history_size"):
        BackendConfig(odometry_history_size=1)
    with pytest.raises(ConfigError, match="max_interpolation_gap"):
        BackendConfig(max_interpolation_gap=0.0)


# ----------------------------------------------------------------------------- the history
def _ramp(n: int, start: int = 0, step: int = 100) -> OdometryHistory:
    h = OdometryHistory(3)
    for k in range(n):
        h.append(start + k * step, np.array([float(k), 0.0, 0.0]))
    return h


def test_history_gap_and_break_are_never_interpolated():
    h = _ramp(5)  # 0 .. 400
    h.append(2000, np.array([10.0, 0.0, 0.0]))  # a gap of 1600
    h.mark_break()
    h.append(2100, np.array([-50.0, 0.0, 0.0]))  # a new segment, 100 later
    h.append(2200, np.array([-49.0, 0.0, 0.0]))
    np.testing.assert_allclose(h.lookup(250, max_gap_ns=500)[0], 2.5)
    np.testing.assert_allclose(h.lookup(1200)[0], 7.0)  # no limit: interpolated
    for t, bracket in ((1200, (400, 2000)), (2050, (2000, 2100))):
        with pytest.raises(StampOutOfRange) as err:
            h.lookup(np.array([100, t]), max_gap_ns=500)
        assert err.value.reason == "in_gap" and err.value.bracket == bracket
        assert err.value.stamp == t
    with pytest.raises(StampOutOfRange, match="trajectory break"):
        h.lookup(2050)  # a break holds without a gap limit
    np.testing.assert_allclose(h.lookup([400, 2000, 2100, 2150], max_gap_ns=500)[:, 0],
                               [4.0, 10.0, -50.0, -49.5])
    np.testing.assert_array_equal(h.segment_of([0, 2000, 2099, 2100, 2200]), [0, 0, 0, 1, 1])


def test_history_break_with_a_clock_reset_keeps_the_old_epoch():
    h = _ramp(5, start=1000)  # 1000 .. 1400, x = 0 .. 4
    h.mark_break()
    h.append(10, np.array([0.0, 0.0, 0.0]))  # the clock went back: a new epoch
    assert len(h) == 6 and h.oldest_stamp == 1000 and h.clock_resets == 1 and h.epoch == 1
    assert h.epoch_spans() == {0: (1000, 1400), 1: (10, 10)}
    np.testing.assert_allclose(h.lookup(1250, epoch=0)[0], 2.5)  # the old clock, exactly
    np.testing.assert_allclose(h.lookup(10)[0], 0.0)  # the current epoch by default
    with pytest.raises(StampOutOfRange) as err:
        h.lookup(1250)
    assert err.value.reason == "too_new"
    with pytest.raises(ValueError):  # without a break, stamps must increase
        h.append(5, np.zeros(3))


def test_history_caps_name_what_dropped_a_stamp():
    h = OdometryHistory(3, max_size=3)
    assert h.eviction_cap(0) is None
    for k in range(6):
        h.append(k * 100, np.zeros(3))
    assert h.evicted == 3 and h.oldest_stamp == 300 and h.eviction_cap(100) == "max_size"
    h = OdometryHistory(3, max_age_ns=250)
    for k in range(6):
        h.append(k * 100, np.zeros(3))
    assert h.oldest_stamp == 300 and h.eviction_cap(100) == "max_age"
    with pytest.raises(ValueError, match="max_size"):
        OdometryHistory(3, max_size=1)


def test_one_hour_of_50hz_3d_odometry_storage():
    n = 3600 * 50
    h = OdometryHistory(7)
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    step = 20_000_000
    for k in range(n):
        pose[0] = k
        h.append(T0 + k * step, pose)
    assert len(h) == n and h.evicted == 0
    capacity = 2048 * 2**7  # doubled from 2048 until it holds 180 000 messages
    assert h.nbytes == capacity * (8 + 7 * 8) + 8 * 8  # stamps, poses, the breaks' 8 slots
    assert h.nbytes < 50e6
    np.testing.assert_allclose(h.lookup([T0, T0 + 1000 * step + step // 2])[:, 0], [0, 1000.5])
    np.testing.assert_allclose(h.lookup(T0 + (n - 1) * step)[0], n - 1)


def test_format_stamp_is_exact_seconds():
    assert format_stamp(T0 + 50_000_001) == "1700000000.050000001 s"
    assert format_stamp(-1) == "-0.000000001 s"


@pytest.mark.parametrize("dim", DIMS)
def test_closure_after_a_break_reanchors_on_a_keyframe_of_its_segment(dim):
    """Across a break the odom frame jumps: ``inv(O_k) O(t_i)`` must stay in one segment."""
    g = group(dim)
    b = Backend(BackendConfig(mode="2d" if dim == 2 else "3d", keyframe_distance=float("inf"),
                              keyframe_angle=4.0, keyframe_time=2.0))
    fine = linear_trajectory(SUB * 2000 + 1, dim, DT / SUB / 1e9 / 2)  # at half speed
    # the odom frame of segment 2 is elsewhere (a step the intake still finds plausible)
    jump = g.between(fine[0], fine[SUB * 4])
    history = b._closures._history  # the intake calls mark_break (trajectory segments)
    for k in range(2000):
        if k == 1010:
            history.mark_break()
        odom = fine[SUB * k] if k < 1010 else g.compose(jump, fine[SUB * k])
        b.add_odometry(T0 + k * DT, pose_to_pose7(odom, dim), cov6(dim))
    kf = b.keyframe_stamps()
    i, j = SUB * 1015 + 1, SUB * 1900 + 1  # t_i is nearer to the keyframe before the break
    assert T0 + 1000 * DT in kf and T0 + 1040 * DT in kf
    out = closure(b, fine, i, j)
    assert out.accepted, out
    k, l_ = out.keyframes
    assert kf[k] == T0 + 1040 * DT
    truth_at = {int(s): fine[SUB * int((s - T0) // DT)] for s in kf[[k, l_]]}
    expected = g.between(truth_at[int(kf[k])], truth_at[int(kf[l_])])
    error = g.between(expected, b.graph.measurements[out.edge])
    if dim == 3:
        error = np.concatenate([error[:3], se3.to_rotation_vector(error[3:])])
    np.testing.assert_allclose(error, 0.0, atol=1e-9)
    out = closure(b, fine, SUB * 1009 + 2, j)  # inside the break: never interpolated
    assert out.reason == "in_gap"
