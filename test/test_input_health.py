"""Input health and save-failure logging, without DDS: stamp gaps, silence, throttles."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
from recording_logger import Logger

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.odometry.stamp_gaps import StampGapCounter
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.ros.graph_file import AUTOSAVE_ERROR_LOG_PERIOD_S, GraphFile
from graph_slam_backend.ros.input_health import LOSS_LOG_PERIOD_S, InputHealth
from graph_slam_backend.session.driver import ODOMETRY, Session
from msg_adapters import parse_frame_id_stamp

COV6 = np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.001]).ravel()


def test_stamp_gaps_count_every_missing_message_of_a_regular_stream():
    rng = np.random.default_rng(1)
    stamps = 10**12 + 10_000_000 * np.arange(5000)
    keep = rng.random(5000) > 0.3
    keep[:20] = True
    counter = StampGapCounter()
    for t in stamps[keep]:
        counter.add(int(t))
    last = int(np.flatnonzero(keep)[-1])
    assert counter.missing == int((~keep[:last]).sum())
    assert counter.gaps == int(np.sum(np.diff(np.flatnonzero(keep)) > 1))


def test_stamp_gaps_ignore_jitter_and_out_of_order_stamps():
    rng = np.random.default_rng(2)
    stamps = 10**12 + (10_000_000 * (np.arange(2000) + rng.uniform(-0.2, 0.2, 2000))).astype(int)
    counter = StampGapCounter()
    for t in stamps:
        counter.add(int(t))
    counter.add(int(stamps[5]))  # older: ignored
    assert counter.gaps == 0 and counter.missing == 0


def test_stamp_gaps_add_run_is_add_on_each_stamp():
    rng = np.random.default_rng(3)
    steps = (10_000_000 * rng.uniform(0.8, 1.2, 3000)).astype(np.int64)
    steps[rng.random(3000) < 0.05] *= 4  # gaps
    steps[rng.random(3000) < 0.02] *= -1  # out of order: ignored
    stamps = 10**12 + np.cumsum(steps)
    one, runs = StampGapCounter(), StampGapCounter()
    start, refused = 0, 0
    for stop in np.cumsum(rng.integers(1, 40, 300)).tolist() + [stamps.size]:
        run = stamps[start:min(stop, stamps.size)]
        for k, t in enumerate(run.tolist()):
            one.add(t, arrived_between=refused if k == 0 else 0)
        runs.add_run(run if start % 2 else run.tolist(), arrived_between=refused)
        refused = int(rng.integers(0, 3))
        start = min(stop, stamps.size)
    assert (runs.gaps, runs.missing) == (one.gaps, one.missing) and runs.gaps > 0
    assert (runs._last, runs._usual, runs._steps) == (one._last, one._usual, one._steps)


def session() -> Session:
    return Session(Backend(BackendConfig(mode="2d")), parse_frame_id_stamp)


def test_session_counts_gaps_and_middleware_loss_and_a_reset_is_no_gap():
    s = session()
    for k in list(range(20)) + list(range(25, 30)):
        s.odometry(10**12 + k * 10**7, [0.01 * k, 0, 0, 0, 0, 0, 1], COV6)
    s.messages_lost(ODOMETRY, 3)
    s.reset()
    s.odometry(5 * 10**12, [0, 0, 0, 0, 0, 0, 1], COV6)
    counters = s.counters()
    assert counters["odometry_missing_estimate"] == 5 and counters["odometry_stamp_gaps"] == 1
    assert counters["odometry_lost_middleware"] == 3
    assert s.backend.last_odometry_stamp == 5 * 10**12


def test_loss_and_silence_are_logged_throttled():
    s, logger, now, last = session(), Logger(), [100.0], [None]
    health = InputHealth(s, threading.Lock(), logger, lambda: 2.0, lambda: last[0],
                         clock=lambda: now[0])
    health.check()
    assert logger.lines == []  # before the first odometry: no silence
    last[0] = 100.0
    health.callback_for(ODOMETRY)(SimpleNamespace(total_count_change=5))
    for _ in range(5):
        now[0] += 1.0
        health.check()
    assert logger.count("warning", "odometry_lost_middleware +5") == 1
    assert logger.count("warning", "no message for") == 1  # at 102 s
    assert health.stats()["odometry_timeouts"] == 1
    health.message_lost(ODOMETRY, SimpleNamespace(total_count_change=2))
    now[0] += 1.0
    health.check()  # within the loss throttle: not yet
    now[0] += LOSS_LOG_PERIOD_S
    health.check()
    assert logger.count("warning", "odometry_lost_middleware +2 (total 7)") == 1
    last[0] = now[0]
    health.check()
    assert logger.count("info", "arrive again") == 1
    now[0] += 3.0
    health.check()
    assert health.stats()["odometry_timeouts"] == 2


def test_failing_autosave_logs_throttled_and_recovers(tmp_path):
    s, logger, now = session(), Logger(), [0.0]
    for k in range(5):
        s.odometry(10**12 + k * 10**8, [1.0 * k, 0, 0, 0, 0, 0, 1], COV6)
    target = [str(tmp_path / "missing-folder" / "graph.g2o")]
    graph_file = GraphFile(s, threading.Lock(), lambda: target[0], logger, clock=lambda: now[0])
    for _ in range(30):
        assert not graph_file.save("autosave")[0]
        now[0] += 5.0
    assert graph_file.counts["saves_failed"] == 30
    expected = 1 + int(30 * 5.0 // AUTOSAVE_ERROR_LOG_PERIOD_S)
    assert logger.count("error") <= expected + 1 and logger.count("error") >= 2
    assert logger.count("error", "more failed autosaves") >= 1
    assert not graph_file.save("~/save_graph")[0]  # an explicit save always logs
    assert logger.lines[-1][0] == "error"
    target[0] = str(tmp_path / "graph.g2o")
    ok, message = graph_file.save("autosave")
    assert ok and "saving works again" in message
    assert graph_file.counts["saves"] == 1


def test_refused_odometry_fills_the_gap_it_leaves():
    """A message that arrived but was refused (here: a NaN pose) is not counted missing."""
    s = session()
    for k in range(30):
        pose = [np.nan if k in (12, 20, 21) else 0.01 * k, 0, 0, 0, 0, 0, 1]
        s.odometry(10**12 + k * 10**7, pose, COV6)
    s.reject(ODOMETRY, "invalid_message")  # an undecodable one, between 29 and 31
    s.odometry(10**12 + 31 * 10**7, [0.31, 0, 0, 0, 0, 0, 1], COV6)
    counters = s.counters()
    assert counters["odometry_received"] == 32
    assert counters["odometry_missing_estimate"] == 0 and counters["odometry_stamp_gaps"] == 0
