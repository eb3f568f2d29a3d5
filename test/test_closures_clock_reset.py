"""Loop closures across a clock reset (epoch-resolved stamps) and covariance-implausible steps."""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.closures.clock_epochs import resolve_closure
from graph_slam_backend.backend.odometry_history import OdometryHistory
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.params.config import BackendConfig

T0 = 1_000_000_000_000  # 1000 s: the first clock
T1 = 1_000_000_000  # 1 s: the clock after the reset
DT = 100_000_000  # 0.1 s
STEP = 0.3  # m per message along x
RESET_AT = 30  # first message of the new clock


def pose7(x: float) -> np.ndarray:
    """A pose7 at ``x`` on the x axis."""
    return np.array([x, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def cov6(variance: float = 1e-4) -> np.ndarray:
    """A small delta covariance."""
    return np.diag([variance] * 3 + [variance / 10] * 3)


def stamp(k: float) -> int:
    """Stamp of message ``k`` (fractional: between messages) in the clock it was sent with."""
    return int(round(T0 + k * DT)) if k < RESET_AT else int(round(T1 + (k - RESET_AT) * DT))


def reset_run(dim: int, restart: bool = False, until: int = 60) -> Backend:
    """Messages ``0 .. until - 1`` at ``x = k STEP``, the clock reset at ``RESET_AT``.

    ``restart``: the odometry starts again at the identity too (a front-end restart).
    """
    b = Backend(BackendConfig(mode=f"{dim}d"))
    for k in range(until):
        x = k * STEP - (RESET_AT * STEP if restart and k >= RESET_AT else 0.0)
        b.add_odometry(stamp(k), pose7(x), cov6())
    assert b.counters.get("odometry_segments_clock_reset", 0) == (until > RESET_AT + 3)
    return b


def closure(b: Backend, ki: float, kj: float):
    """The true loop closure between messages ``ki`` and ``kj`` (fractional: interpolated)."""
    return b.add_loop_closure(stamp(ki), stamp(kj), pose7((kj - ki) * STEP), cov6(1e-6))


def keyframe_x(b: Backend, k: int) -> float:
    """True x of keyframe ``k`` (from its odometry pose and clock)."""
    s = int(b.keyframe_stamps()[k])
    return (s - T0) / DT * STEP if s >= T0 else (RESET_AT + (s - T1) / DT) * STEP


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("restart", [False, True])
def test_closures_across_the_reset_are_reanchored_exactly_and_align(dim, restart):
    b = reset_run(dim, restart)
    inside = closure(b, 41.5, 55.0)  # both in the new clock, before every old stamp
    back = closure(b, 10.5, 50.0)  # t_i > t_j as numbers: back to the old clock
    assert inside.accepted and back.accepted, (inside, back)
    assert b.counters.get("closures_rejected_stamp_order", 0) == 0
    g = group(dim)
    for out in (inside, back):
        k, l_ = out.keyframes
        z = b.graph.measurements[out.edge]
        np.testing.assert_allclose(g.to_pose7(z)[:3], [keyframe_x(b, l_) - keyframe_x(b, k), 0, 0],
                                   atol=1e-9)
    assert b.keyframe_stamps()[back.keyframes[0]] >= T0  # re-anchored in the old epoch
    before = b.keyframe_poses()[-1, 0]
    assert abs(before - keyframe_x(b, b.num_keyframes - 1)) > 0.2  # the segment is off
    b.optimize_now()
    x = b.keyframe_poses()[:, 0]
    truth = np.array([keyframe_x(b, k) for k in range(b.num_keyframes)])
    np.testing.assert_allclose(x - x[0], truth - truth[0], atol=2e-3)  # the link gave way


@pytest.mark.parametrize("dim", [2, 3])
def test_closure_queued_in_the_old_clock_is_rejected_at_the_reset(dim):
    b = reset_run(dim, until=RESET_AT)
    out = b.add_loop_closure(stamp(10), T0 + (RESET_AT + 2) * DT, pose7(22 * STEP), cov6())
    assert out.status == "queued"
    for k in range(RESET_AT, 60):
        b.add_odometry(stamp(k), pose7(k * STEP), cov6())
    assert b.pending_closures == 0
    assert b.counters["closures_rejected_clock_reset"] == 1
    assert b.counters.get("closures_accepted", 0) == 0


@pytest.mark.parametrize("dim", [2, 3])
def test_closure_in_the_new_clock_waits_for_a_held_reset(dim):
    b = reset_run(dim, until=RESET_AT + 2)  # two messages of the new clock held
    assert b.counters["odometry_held"] == 2 and b.counters.get("odometry_segments", 0) == 0
    out = b.add_loop_closure(stamp(RESET_AT), stamp(RESET_AT + 4), pose7(4 * STEP), cov6())
    assert out.status == "queued"
    for k in range(RESET_AT + 2, 40):
        b.add_odometry(stamp(k), pose7(k * STEP), cov6())
    assert b.counters["odometry_segments_clock_reset"] == 1
    assert b.counters["closures_accepted"] == 1 and b.pending_closures == 0


@pytest.mark.parametrize("dim", [2, 3])
def test_late_closure_between_old_places_is_resolved_in_the_old_clock(dim):
    b = reset_run(dim)
    out = closure(b, 5.5, 25.5)  # sent after the reset, both stamps in the old clock
    assert out.accepted
    k, l_ = out.keyframes
    assert b.keyframe_stamps()[k] >= T0 and b.keyframe_stamps()[l_] >= T0
    np.testing.assert_allclose(group(dim).to_pose7(b.graph.measurements[out.edge])[0],
                               keyframe_x(b, l_) - keyframe_x(b, k), atol=1e-9)


def test_rejections_across_epochs_keep_their_reasons():
    b = reset_run(2)
    # both in the new clock, reversed: no older epoch holds t_i (it is after the old clock)
    assert closure(b, 50.0, 40.0).reason == "stamp_order"
    assert b.add_loop_closure(10, stamp(50), pose7(0.0), cov6()).reason == "unknown_stamp"
    c = b.counters
    assert c["closures_rejected_stamp_order"] == 1 and c["closures_rejected_unknown_stamp"] == 1


def test_overlapping_epochs_take_the_newest_valid_one():
    spans = [(500, 1000), (900, 950)]  # the clock went back into the older epoch's span
    assert resolve_closure(920, 940, spans, 10) == (1, 1)  # ambiguous: the newest
    assert resolve_closure(980, 940, spans, 10) == (0, 1)  # only the older one is valid
    assert resolve_closure(600, 990, spans, 10) == (0, 0)  # late: beyond the current + horizon
    assert resolve_closure(600, 955, spans, 10) == (0, 1)  # within the horizon: waits
    assert resolve_closure(960, 955, spans, None) == (0, 1)  # t_i > t_j: the older clock
    assert resolve_closure(1200, 955, spans, None)[0] == "stamp_order"
    assert resolve_closure(100, 940, spans, 10)[0] == "unknown_stamp"
    assert resolve_closure(1, 2, [None], 10) == (None, None)  # no odometry yet
    held = [*spans, (930, 935)]  # a held reset: a provisional newest epoch
    assert resolve_closure(932, 940, held, 10) == (2, 2)
    assert resolve_closure(920, 940, held, 10) == (1, 2)


def test_save_and_load_keep_old_epoch_keyframes_reachable(tmp_path):
    b = reset_run(2)
    b.save(tmp_path / "g.g2o")
    r = Backend.load(tmp_path / "g.g2o", BackendConfig(mode="2d"))
    old_kf = int(b.keyframe_stamps()[10])
    for k in range(60, 70):
        r.add_odometry(stamp(k), pose7(k * STEP), cov6())
    kj = 65.0
    out = r.add_loop_closure(old_kf, stamp(kj), pose7(0.0), cov6())
    assert out.accepted, out
    assert r.keyframe_stamps()[out.keyframes[0]] == old_kf
    assert r._closures._history.epoch == 1


def test_age_cap_drops_older_epochs_as_time_goes_on():
    h = OdometryHistory(3, max_age_ns=1000)
    for k in range(10):
        h.append(10_000 + k * 100, np.zeros(3))  # 10 000 .. 10 900
    h.mark_break(clock_reset=True)
    for k in range(5):
        h.append(50 + k * 100, np.zeros(3))  # 50 .. 450: 400 ns since the reset
    # the old epoch ages on from the reset: 10 900 is 400 ns old, 10 300 is 1000 ns old
    assert h.epoch_spans() == {0: (10_300, 10_900), 1: (50, 450)}
    for k in range(5, 12):
        h.append(50 + k * 100, np.zeros(3))
    assert list(h.epoch_spans()) == [1] and h.oldest_stamp == 150


@pytest.mark.parametrize("dim", [2, 3])
def test_jump_far_outside_its_covariance_is_held_at_a_low_rate(dim):
    """At 1 Hz a 5 m jump is 5 m/s, inside max_linear_speed; its covariance gives it away."""
    one_hz = 10 * DT

    def run(config: BackendConfig, jump: float, spike: bool) -> Backend:
        b = Backend(config)
        for k in range(40):
            x = k * STEP + (jump if k >= 20 and (k == 20 or not spike) else 0.0)
            b.add_odometry(T0 + k * one_hz, pose7(x), cov6(1e-6))
        return b

    config = BackendConfig(mode=f"{dim}d")
    persistent = run(config, 5.0, spike=False)
    assert persistent.counters["odometry_segments_teleport"] == 1
    x = persistent.keyframe_poses()[:, 0]
    assert np.all(np.diff(x) < 1.0)  # not chained through the jump
    spike = run(config, 5.0, spike=True)
    assert spike.counters["odometry_rejected_teleport"] == 1
    assert EdgeKind.SEGMENT_LINK not in spike.graph.edge_kind.tolist()
    off = run(BackendConfig(mode=f"{dim}d", max_step_mahalanobis=float("inf")), 5.0, False)
    assert off.counters.get("odometry_held", 0) == 0  # the speed limits alone miss it
    normal = run(config, 0.0, spike=False)  # every 0.3 m step is 212 sigmas: not an outlier
    assert normal.counters.get("odometry_held", 0) == 0
    assert normal.counters["odometry_accepted"] == 40
