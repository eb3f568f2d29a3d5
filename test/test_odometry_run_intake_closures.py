"""The second round of the batched intake: each vectorised piece equals its per-message form.

* the interval covariance of a run (:meth:`IntervalCovariance.add_run`) equals
  :meth:`~IntervalCovariance.add_delta` per message and :meth:`~IntervalCovariance.covariance`
  at each keyframe, bit for bit, across folds of the buffer and with a held buffer;
* one-stamp :meth:`OdometryHistory.lookup` (the scalar fast path) equals the array lookup,
  raising the same errors (out of range, gaps, breaks, clock epochs);
* the planar watch over a run (:meth:`PlanarMotionWatch.add_run`) counts and warns as
  :meth:`~PlanarMotionWatch.add` per pose;
* a session fed runs with the publications taken at each message's arrival
  (:func:`paced_odometry_batch`) counts, marks and publishes as one fed message by message
  with the same publication loop (what replay did per message).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from test_odometry_run_intake import assert_same_backend, stream

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.odometry.keyframing import IntervalCovariance
from graph_slam_backend.backend.odometry.planar_motion import PlanarMotionWatch
from graph_slam_backend.backend.odometry_history import OdometryHistory, StampOutOfRange
from graph_slam_backend.geometry import group
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import Session
from graph_slam_backend.session.replay_feed import paced_odometry_batch


def _motions(dim: int, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Relative poses and SPD covariances of ``n`` messages."""
    g = group(dim)
    size = g.TANGENT_SIZE
    if dim == 2:
        rel = rng.normal(0.0, 1.0, (n, 3))
    else:
        from graph_slam_backend.geometry import se3

        rel = np.concatenate([rng.normal(0.0, 1.0, (n, 3)),
                              se3.from_rotation_vector(rng.normal(0.0, 0.5, (n, 3)))], -1)
    a = rng.normal(0.0, 0.1, (n, size, size))
    return rel, a @ np.swapaxes(a, -1, -2) + 1e-3 * np.eye(size)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("mode", ["delta", "fixed"])
def test_interval_run_equals_per_message(dim, mode):
    rng = np.random.default_rng(dim)
    size = group(dim).TANGENT_SIZE
    one = IntervalCovariance(dim, mode, np.eye(size), 1e-9)
    bulk = IntervalCovariance(dim, mode, np.eye(size), 1e-9)
    for run_size in (5, 300, 1, 700, 40, 2, 600):  # intervals over many folds and runs
        rel, cov = _motions(dim, run_size, rng)
        if run_size == 40 and mode == "delta":  # an unknown covariance: defaulted
            one.add_delta(rel[0], None)
            bulk.add_delta(rel[0], None)
        ends = sorted(rng.choice(run_size, size=min(run_size, 3), replace=False).tolist())
        if run_size == 700:  # one interval over two folds, after a held buffer
            ends = [650]
        expected = []
        for m in range(run_size):
            if mode == "delta":
                one.add_delta(rel[m], cov[m])
            else:
                one.messages += 1
            if m in ends:
                expected.append(one.covariance(rel[m]))
                one.reset(None)
        got = bulk.add_run(rel, cov if mode == "delta" else None, ends)
        assert len(got) == len(expected)
        for (c1, d1), (c2, d2) in zip(expected, got, strict=True):
            assert d1 == d2 and np.array_equal(c1, c2)
        assert one.messages == bulk.messages and one.unknown == bulk.unknown
        assert one._count == bulk._count and np.array_equal(one._sum, bulk._sum)
        assert np.array_equal(one._rel[:one._count], bulk._rel[:bulk._count])
        assert np.array_equal(one.state()["sum"], bulk.state()["sum"])


def test_interval_run_refuses_absolute_mode():
    interval = IntervalCovariance(2, "absolute", np.eye(3), 1e-9)
    with pytest.raises(ValueError):
        interval.add_run(np.zeros((1, 3)), np.zeros((1, 3, 3)), [])


def _lookup_or_error(history: OdometryHistory, stamp, gap, epoch) -> tuple:
    try:
        return "pose", history.lookup(stamp, gap, epoch)
    except StampOutOfRange as exc:
        return "error", (exc.reason, str(exc), exc.stamp, exc.bracket, exc.across_break)


@pytest.mark.parametrize("dim", [2, 3])
def test_one_stamp_lookup_equals_array_lookup(dim):
    rng = np.random.default_rng(7)
    g = group(dim)
    history = OdometryHistory(g.POSE_SIZE)
    stamps = 10**9 + np.cumsum(rng.integers(10**7, 6 * 10**7, 300))
    stamps[120:] += 5 * 10**9  # a gap
    rel, _ = _motions(dim, 300, rng)
    for k, (stamp, pose) in enumerate(zip(stamps.tolist(), rel, strict=True)):
        if k == 200:
            history.mark_break()
        if k == 250:
            history.mark_break(clock_reset=True)
        history.append(stamp - (10**9 if k >= 250 else 0), pose)
    kept = history.stamps
    probes = np.concatenate([kept, kept[:-1] + np.diff(kept) // 3, [kept[0] - 1, kept[-1] + 1,
                                                                     0, 2 * kept[-1]]])
    results = 0
    for stamp in probes.tolist():
        for gap in (None, 10**9):
            for epoch in (None, 0, 1, 5):
                scalar = _lookup_or_error(history, int(stamp), gap, epoch)
                for cast in (np.int64(stamp),):
                    assert _lookup_or_error(history, cast, gap, epoch)[0] == scalar[0]
                array = _lookup_or_error(history, np.array([stamp]), gap, epoch)
                assert scalar[0] == array[0]
                if scalar[0] == "pose":
                    assert scalar[1].shape == (g.POSE_SIZE,)
                    assert np.array_equal(scalar[1], array[1][0])
                    results += 1
                else:
                    assert scalar[1] == array[1]
    assert results > 500


def test_planar_watch_run_equals_per_pose(caplog):
    rng = np.random.default_rng(3)
    from graph_slam_backend.geometry import se3

    n = 400
    tilt = np.where(np.arange(n) > 250, 0.2, 1e-4) * rng.normal(size=n)
    quats = se3.from_rotation_vector(np.stack([tilt, tilt, rng.normal(size=n)], -1))
    z = np.where((np.arange(n) > 100) & (np.arange(n) < 120), 0.5, 0.0)
    poses = np.concatenate([rng.normal(size=(n, 2)), z[:, None], quats], -1)
    stamps = 10**9 + 10**7 * np.arange(n)
    accepted = rng.random(n) > 0.1
    logs = []
    counts = []
    for batched in (False, True):
        caplog.clear()
        watch = PlanarMotionWatch(0.05, 0.1)
        with caplog.at_level(logging.WARNING):
            if batched:
                for a, b in ((0, 1), (1, 90), (90, 300), (300, n)):
                    watch.add_run(stamps[a:b], poses[a:b], accepted[a:b])
            else:
                for k in np.flatnonzero(accepted):
                    watch.add(int(stamps[k]), poses[k])
        logs.append([r.getMessage() for r in caplog.records])
        counts.append(watch.out_of_plane)
    assert counts[0] == counts[1] > 20
    assert logs[0] == logs[1] and len(logs[0]) == 1


def _per_message_paced(session: Session, messages: list[dict], arrivals: list[int]) -> list:
    """Session.odometry per message, publishing what is due after each (replay's loop)."""
    published = []
    for i, m in enumerate(messages):
        session.odometry(m["stamp"], m["pose7"], m["cov"], m["frame"])
        if session.outputs_due(arrivals[i]):
            published.append((arrivals[i], session.take_outputs()))
            session.published(arrivals[i])
    return published


@pytest.mark.parametrize("dim", [2, 3])
def test_paced_session_batch_equals_per_message(dim):
    config = BackendConfig(mode=f"{dim}d")
    messages, _ = stream(dim)
    clean = [m for m in messages if m["cov"] is not None]
    # arrivals jitter around the stamps: some messages find the outputs due, some not
    rng = np.random.default_rng(5)
    arrivals = (np.arange(len(clean)) * 37_000_000 + rng.integers(0, 30_000_000, len(clean)))
    arrivals = np.maximum.accumulate(arrivals).tolist()
    one, bulk = Session(Backend(config), int), Session(Backend(config), int)
    expected = _per_message_paced(one, clean, arrivals)
    got, start = [], 0
    for stop in (3, 4, 90, 200, 201, len(clean)):
        part = clean[start:stop]
        _, pubs = paced_odometry_batch(
            bulk, [m["stamp"] for m in part], np.array([m["pose7"] for m in part]),
            np.array([m["cov"] for m in part]), [m["frame"] for m in part], None,
            arrivals[start:stop])
        got.extend((arrivals[start + i], due) for i, due in pubs)
        start = stop
    assert got == expected and len(expected) > 50
    assert any(due.graph for _, due in expected) and any(not due.graph for _, due in expected)
    assert one.counters() == bulk.counters()
    assert one.pending == bulk.pending
    assert one.outputs_due(arrivals[-1] + 1) == bulk.outputs_due(arrivals[-1] + 1)
    assert_same_backend(one.backend, bulk.backend)


def test_session_batch_without_callback_equals_per_message():
    """``odometry_batch`` with no per-message step keeps the session's bookkeeping in one call."""
    from graph_slam_backend.session.replay_feed import odometry_batch

    config = BackendConfig(mode="2d")
    messages, _ = stream(2)
    clean = [m for m in messages if m["cov"] is not None]
    one, bulk = Session(Backend(config), int), Session(Backend(config), int)
    for m in clean:
        one.odometry(m["stamp"], m["pose7"], m["cov"], m["frame"])
    for a, b in ((0, 50), (50, 51), (51, len(clean))):
        part = clean[a:b]
        odometry_batch(bulk, [m["stamp"] for m in part], np.array([m["pose7"] for m in part]),
                       np.array([m["cov"] for m in part]), [m["frame"] for m in part])
    assert one.counters() == bulk.counters() and one.pending == bulk.pending
    assert one.take_news() == bulk.take_news()
    assert_same_backend(one.backend, bulk.backend)
