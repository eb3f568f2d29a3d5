"""The driver shared by the node and replay (graph_slam_backend.session.driver), ROS-free.

Time is passed in (integer nanoseconds), so coalescing, the optimization cadence and the
counting of rejected messages are tested without DDS or threads.  The last test feeds one
stream with faulty messages through the node's intake (no DDS) and through ``replay`` of a
bag made from it, and compares the counters that ``~/stats`` and ``summary.json`` report.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from graph_slam_backend.backend import Backend, run_optimization
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import (
    LOOP_CLOSURE,
    ODOMETRY,
    Outputs,
    Session,
    SessionConfig,
    StaleOptimization,
    rejection_of,
)
from graph_slam_backend.validation.reasons import Reason
from msg_adapters import InvalidPoseError, parse_frame_id_stamp

MS = 1_000_000
T0 = 5_000_000_000
DT = 100 * MS
COV = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4])
IDENTITY = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def _pose(x: float) -> tuple[float, ...]:
    return (x, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def _stamp_text(ns: int) -> str:
    return f"{ns // 10**9}.{ns % 10**9:09d}"


def _session(**kwargs) -> Session:
    return Session(Backend(BackendConfig(mode="2d")), parse_frame_id_stamp,
                   SessionConfig(**kwargs))


def _drive(session: Session, n: int, step: float = 0.1) -> None:
    for k in range(n):
        session.odometry(T0 + k * DT, _pose(step * k), COV, frame_id="odom")


# ------------------------------------------------------------------------ inputs -> outputs
def test_odometry_makes_pose_due_and_keyframes_the_graph() -> None:
    s = _session()
    assert s.pending == Outputs() and not s.pending and s.wait_ns(0) is None
    out = s.odometry(T0, IDENTITY, COV, frame_id="odom")  # first message: a keyframe
    assert out.accepted and out.keyframe == 0
    assert s.pending == Outputs(graph=True, pose=True) and s.take_news()
    assert not s.take_news()  # already pending: nothing new for the worker
    assert s.take_outputs() == Outputs(True, True) and not s.pending
    s.odometry(T0 + DT, _pose(0.1), COV, frame_id="odom")  # no keyframe (0.1 m < 0.5 m)
    assert s.pending == Outputs(graph=False, pose=True) and s.take_news()
    rejected = s.odometry(T0 + DT, _pose(0.2), COV, frame_id="odom")  # duplicate stamp
    assert not rejected.accepted and not s.take_news()


def test_coalescing_interval_and_duty() -> None:
    s = _session(publish_min_interval_s=0.05, publish_max_duty=0.2)
    s.odometry(T0, IDENTITY, COV, frame_id="odom")
    now = 1_000 * MS
    assert s.outputs_due(now) and s.wait_ns(now) == 0  # never published: at once
    s.take_outputs()
    s.published(now)  # instantaneous: the interval alone
    s.odometry(T0 + DT, _pose(0.1), COV, frame_id="odom")
    assert not s.outputs_due(now + 49 * MS) and s.wait_ns(now + 49 * MS) == MS
    assert s.outputs_due(now + 50 * MS)
    s.take_outputs()
    s.published(now + 50 * MS, took_ns=30 * MS)  # 30 ms at 20 % duty: 150 ms
    s.odometry(T0 + 2 * DT, _pose(0.2), COV, frame_id="odom")
    assert not s.outputs_due(now + 199 * MS) and s.outputs_due(now + 200 * MS)
    s.request_outputs(now=True)  # reset / resume: at once, both outputs
    assert s.outputs_due(now + 51 * MS) and s.take_outputs() == Outputs(True, True)


def test_coalescing_by_bytes_on_the_wire() -> None:
    s = _session(publish_min_interval_s=0.05, publish_max_duty=0.2,
                 publish_max_bytes_per_s=8e6)
    s.odometry(T0, IDENTITY, COV, frame_id="odom")
    now = 1_000 * MS
    s.take_outputs()
    s.published(now, took_ns=30 * MS, size_bytes=16_000_000)  # 16 MB at 8 MB/s: 2 s
    s.odometry(T0 + DT, _pose(0.1), COV, frame_id="odom")
    assert not s.outputs_due(now + 1_999 * MS) and s.wait_ns(now + 1_999 * MS) == MS
    assert s.outputs_due(now + 2_000 * MS)
    s.take_outputs()
    s.published(now + 2_000 * MS, took_ns=30 * MS, size_bytes=100_000)  # the duty's 150 ms
    s.odometry(T0 + 2 * DT, _pose(0.2), COV, frame_id="odom")
    assert not s.outputs_due(now + 2_149 * MS) and s.outputs_due(now + 2_150 * MS)
    s.request_outputs(now=True)  # an optimization, a reset: at once, whatever the size
    assert s.outputs_due(now + 2_151 * MS)
    with pytest.raises(ValueError, match="publish_max_bytes_per_s"):
        SessionConfig(publish_max_bytes_per_s=0.0)


def test_outputs_only_after_optimizations() -> None:
    s = _session(outputs_on_input=False)
    _drive(s, 20)
    assert not s.pending and not s.take_news()
    s.tick(0)
    assert s.optimize_now() is not None
    assert s.pending == Outputs(True, True) and s.outputs_due(0)


def test_loop_closures_trigger_the_graph_once_decided() -> None:
    s = _session()
    _drive(s, 20)
    s.take_outputs()
    ahead = s.loop_closure(T0 + 40 * DT, _stamp_text(T0), _pose(4.0), COV)  # queued
    assert ahead.status == "queued" and not s.pending.graph
    bad = s.loop_closure(T0 + 19 * DT, "not-a-stamp", _pose(1.9), COV)
    assert bad.reason == Reason.BAD_FRAME_ID_STAMP and not s.pending.graph
    # a newer stamp a later keyframe can no longer be nearer to (closure_anchoring)
    ok = s.loop_closure(T0 + 10 * DT, _stamp_text(T0), _pose(1.0), COV)
    assert ok.accepted and s.pending == Outputs(graph=True, pose=False)
    c = s.counters()
    assert c["closures_received"] == c["loop_closure_messages"] == 3
    assert c["closures_rejected_bad_frame_id_stamp"] == 1


# ------------------------------------------------------------------------ rejections
def test_rejection_reasons_of_reader_errors() -> None:
    assert rejection_of(InvalidPoseError("non_finite", "nan")) == (Reason.INVALID_POSE,
                                                                   "non_finite")
    assert rejection_of(ValueError("bad")) == (Reason.INVALID_MESSAGE, None)
    assert rejection_of(TypeError("bad")) == (Reason.INVALID_MESSAGE, None)
    assert rejection_of(RuntimeError("bug")) == (Reason.INTERNAL_ERROR, None)
    assert rejection_of(RuntimeError("cdr"), undecodable=True) == (Reason.INVALID_MESSAGE,
                                                                   None)


def test_rejected_messages_are_counted_by_the_backend() -> None:
    s = _session()
    _drive(s, 3)
    s.take_outputs()
    s.reject_error(ODOMETRY, InvalidPoseError("zero_quaternion", "q = 0"))
    s.reject_error(ODOMETRY, RuntimeError("truncated"), undecodable=True)
    s.reject(LOOP_CLOSURE, Reason.INTERNAL_ERROR, "bug")
    s.reject_error(LOOP_CLOSURE, ValueError("no"))
    with pytest.raises(ValueError):
        s.reject("ground_truth", Reason.INVALID_MESSAGE)
    assert not s.pending  # a rejection publishes nothing
    c = s.counters()
    assert c["odometry_received"] == c["odometry_messages"] == 5
    assert c["odometry_accepted"] == 3
    assert c["odometry_rejected_invalid_pose"] == 1
    assert c["odometry_rejected_invalid_message"] == 1
    assert c["closures_received"] == c["loop_closure_messages"] == 2
    assert c["closures_rejected_internal_error"] == 1
    assert c["closures_rejected_invalid_message"] == 1
    stats = s.stats()
    assert {k: stats[k] for k in c if k != "keyframes"} == {k: c[k] for k in c
                                                           if k != "keyframes"}
    assert stats["keyframes"] == s.backend.num_keyframes
    assert set(stats) - set(c) == {"edges", "pending_closures", "needs_optimization",
                                   "optimization_run_ms"}


# ------------------------------------------------------------------------ optimization
def test_timer_ticks_and_optimization_cadence() -> None:
    s = _session()
    assert s.timer_ticks(T0) == []  # starts the timer: first tick one period later
    assert s.timer_ticks(T0 + 999 * MS) == []
    assert s.timer_ticks(T0 + 3_500 * MS) == [T0 + k * 1_000 * MS for k in (1, 2, 3)]
    assert s.optimize_now() is None  # no tick yet
    s.tick(T0)
    assert s.optimization_requested and s.wait_ns(T0) == 0
    assert s.optimize_now() is None  # requested, but the graph has not changed
    assert not s.optimization_requested and s.timer_ticks_seen == 1
    _drive(s, 20)
    s.tick(T0)
    summary = s.optimize_now()
    assert summary is not None and summary.accepted
    assert s.pending == Outputs(True, True) and s.outputs_due(0)
    assert s.optimize_now() is None and s.optimize_now(force=True) is not None


def test_optimization_off_the_lock_and_stale_results() -> None:
    s = _session()
    _drive(s, 20)
    s.take_outputs()
    assert s.prepare_optimization() is None  # not requested
    s.tick(0)
    prepared = s.prepare_optimization()
    assert prepared is not None and not s.optimization_requested
    result = run_optimization(prepared.snapshot)
    assert s.apply_optimization(prepared, result).accepted
    assert s.pending == Outputs(True, True)
    again = s.prepare_optimization(force=True)
    s.reset(Backend(BackendConfig(mode="2d")))  # ~/reset with new parameters
    with pytest.raises(StaleOptimization):
        s.apply_optimization(again, run_optimization(again.snapshot))
    assert s.backend.num_keyframes == 0


def test_reset_keeps_counters_and_publishes_at_once() -> None:
    s = _session()
    _drive(s, 10)
    s.take_outputs()
    s.published(0)
    s.reset()
    assert s.backend.num_keyframes == 0 and s.outputs_due(1)
    assert s.counters()["odometry_messages"] == 10


# ------------------------------------------------------------------------ node vs replay
def _stream(typestore_types) -> list[tuple[str, int, object]]:
    """``(role, log_time, message or raw bytes)``: valid and faulty odometry and closures."""
    from msg_adapters import make_pose_with_covariance_stamped as make

    items: list[tuple[str, int, object]] = []
    for k in range(60):
        t = T0 + k * DT
        pose, frame = list(_pose(0.1 * k)), "odom"
        if k == 7:
            frame = "world"  # odometry_rejected_bad_frame
        elif k == 10:
            pose[3:] = [0.0, 0.0, 0.0, 0.0]  # invalid_pose (zero_quaternion)
        elif k == 12:
            pose[0] = float("nan")  # invalid_pose (non_finite)
        elif k == 14:
            pose[3:] = [0.0, 0.0, 0.9, 1.2]  # invalid_pose (non_unit_quaternion)
        elif k == 16:
            pose[1] = 1e12  # invalid_pose (translation_too_large)
        msg = make(typestore_types, t, frame, pose, COV)
        items.append((ODOMETRY, t, msg))
        if k == 20:  # duplicate stamp
            items.append((ODOMETRY, t + 1, make(typestore_types, t, "odom", pose, COV)))
        if k == 25:  # undecodable: truncated CDR
            items.append((ODOMETRY, t + 2, b"truncated"))
    end = T0 + 59 * DT
    closures = [
        (_stamp_text(T0), end, _pose(5.9)),  # accepted
        ("not-a-stamp", end, _pose(5.9)),  # bad_frame_id_stamp
        (_stamp_text(end), T0, _pose(5.9)),  # stamp_order
        (_stamp_text(T0 + DT), end, (5.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),  # invalid_pose
    ]
    for i, (frame, stamp_j, pose) in enumerate(closures):
        items.append((LOOP_CLOSURE, end + 1 + i, make(typestore_types, stamp_j, frame, pose,
                                                        COV)))
    items.append((LOOP_CLOSURE, end + 10, b"\x00\x01\x00\x00broken"))
    return items


def test_node_intake_and_replay_count_the_same(tmp_path) -> None:
    """One stream through the node's intake (no DDS) and through replay of a bag of it."""
    pytest.importorskip("rclpy")
    from rclpy.serialization import deserialize_message, serialize_message

    from graph_slam_backend.bags.bag_io import BagWriter
    from graph_slam_backend.bags.replay.replay import ReplayOptions, replay
    from graph_slam_backend.ros.message_feed import feed_message, pose_limits
    from msg_adapters import RclpyTypes

    types = RclpyTypes()
    msg_class = types.get("geometry_msgs/msg/PoseWithCovarianceStamped")
    config = BackendConfig(mode="2d", optimization_period=1.0)
    items = _stream(types)

    # the node's path: rclpy messages (an undecodable one never gets past deserialization)
    session = Session(Backend(config), parse_frame_id_stamp)
    limits = pose_limits(config)
    for role, log_time, item in items:
        for tick in session.timer_ticks(log_time):
            session.tick(tick)
            session.optimize_now()
        raw = item if isinstance(item, bytes) else serialize_message(item)
        try:
            msg = deserialize_message(raw, msg_class)
        except Exception as exc:
            session.reject_error(role, exc, undecodable=True)
            continue
        feed_message(session, role, msg, limits, contextlib.nullcontext())
    # the stream ends: replay inserts the closures still waiting for a later keyframe (a
    # node takes them with its next odometry)
    session.backend.end_of_input()
    session.optimize_now(force=True)
    node_stats = session.stats()

    with BagWriter(tmp_path / "bag") as w:
        for topic in (ODOMETRY, LOOP_CLOSURE):
            w.add_topic(topic, "geometry_msgs/msg/PoseWithCovarianceStamped")
        for role, log_time, item in items:
            w.write_raw(role, log_time, item if isinstance(item, bytes)
                        else serialize_message(item))
    for fast in (True, False):
        result = replay(tmp_path / "bag", config, options=ReplayOptions(fast_decode=fast))
        summary = result.summary
        assert summary["counters"] == session.counters(), fast
        assert summary["keyframes"] == node_stats["keyframes"]
        assert summary["edges"] == node_stats["edges"]
        assert summary["closures"]["pending_at_end"] == node_stats["pending_closures"]

    c = session.counters()
    odometry = sum(1 for role, _, _ in items if role == ODOMETRY)
    closures = len(items) - odometry
    assert c["odometry_messages"] == c["odometry_received"] == odometry
    assert c["loop_closure_messages"] == c["closures_received"] == closures
    assert c["odometry_rejected_bad_frame"] == 1
    assert c["odometry_rejected_invalid_pose"] == 4
    assert c["odometry_rejected_duplicate_stamp"] == 1
    assert c["odometry_rejected_invalid_message"] == 1
    assert c["closures_accepted"] == 1
    assert c["closures_rejected_bad_frame_id_stamp"] == 1
    assert c["closures_rejected_stamp_order"] == 1
    assert c["closures_rejected_invalid_pose"] == 1
    assert c["closures_rejected_invalid_message"] == 1
    rejected = sum(v for k, v in c.items() if k.startswith("odometry_rejected_"))
    assert c["odometry_accepted"] + rejected == c["odometry_received"]
    assert summary["odometry"]["rejected"] == rejected
    old = ("odometry_invalid_", "loop_closure_invalid_")  # the node's names before
    assert not any(name.startswith(old) for name in node_stats)


def _walk(session: Session, first: int, count: int, aside: bool = False) -> None:
    """Odometry ``first .. first+count-1`` at 10 Hz, 0.1 m apart (``aside``: paused)."""
    for k in range(first, first + count):
        if aside:
            session.set_aside(ODOMETRY)
        else:
            session.odometry(T0 + k * DT, _pose(0.1 * k), COV.ravel(), "odom", None)


def test_set_aside_counts_and_changes_nothing_else() -> None:
    session = Session(Backend(BackendConfig(keyframe_distance=0.0)), parse_frame_id_stamp)
    _walk(session, 0, 20)
    before = session.stats()
    _walk(session, 20, 30, aside=True)
    session.set_aside(LOOP_CLOSURE)
    during = session.stats()
    assert during["odometry_paused"] == 30 and during["closures_paused"] == 1
    assert {k: v for k, v in during.items() if not k.endswith("_paused")} == {
        k: v for k, v in before.items() if not k.endswith("_paused")}
    with pytest.raises(ValueError, match="role"):
        session.set_aside("gps")


def test_the_first_odometry_after_the_pause_is_chained_in() -> None:
    """6 m in 6 s set aside: chained to the last message taken, no segment, no loss.

    With ``delta`` covariances the step's covariance is scaled by the 61 steps it spans;
    unscaled, the step is 431 sigmas of one message's covariance: a teleport.
    """
    cfg = BackendConfig(keyframe_distance=0.0)
    session = Session(Backend(cfg), parse_frame_id_stamp)
    _walk(session, 0, 20)
    _walk(session, 20, 60, aside=True)
    _walk(session, 80, 20)
    counters = session.counters()
    assert counters["odometry_accepted"] == 40 and counters["keyframes"] == 40
    assert counters.get("odometry_segments", 0) == 0 and counters.get("odometry_held", 0) == 0
    assert counters["odometry_stamp_gaps"] == 0 and counters["odometry_missing_estimate"] == 0
    poses = session.backend.keyframe_poses()
    assert poses[20, 0] - poses[19, 0] == pytest.approx(6.1)
    plain = Session(Backend(cfg), parse_frame_id_stamp)
    _walk(plain, 0, 20)
    _walk(plain, 80, 20)  # the same jump, not announced: a teleport, a new segment
    assert plain.counters()["odometry_segments"] == 1


def test_a_rejected_first_message_after_the_pause_leaves_the_scale_to_the_next() -> None:
    session = Session(Backend(BackendConfig(keyframe_distance=0.0)), parse_frame_id_stamp)
    _walk(session, 0, 20)
    _walk(session, 20, 60, aside=True)
    rejected = session.odometry(T0 + 80 * DT, _pose(8.0), COV.ravel(), "laser", None)
    assert rejected.reason == Reason.BAD_FRAME
    _walk(session, 81, 20)
    counters = session.counters()
    assert counters["odometry_accepted"] == 40 and counters.get("odometry_segments", 0) == 0
