"""Optimization wall times: RunTimes, the session's stats and replay's summary.json."""

from __future__ import annotations

import numpy as np

from graph_slam_backend.backend import Backend, run_optimization
from graph_slam_backend.bags.replay.replay_summary import _run_times
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import Session
from graph_slam_backend.session.run_times import RunTimes
from msg_adapters import parse_frame_id_stamp


def test_run_times_quantiles_count_total_and_max():
    times = RunTimes(window=100)
    assert times.as_dict() == {"count": 0, "total_ms": 0.0, "p50_ms": None, "p95_ms": None,
                               "max_ms": None}
    values = np.arange(1.0, 201.0)  # 1 .. 200 ms
    for v in values:
        times.add(v)
    out = times.as_dict()
    assert out["count"] == 200 and out["total_ms"] == values.sum() and out["max_ms"] == 200.0
    recent = values[-100:]  # the quantiles are over the window only
    assert out["p50_ms"] == np.percentile(recent, 50) and out["p95_ms"] == np.percentile(recent, 95)


def test_session_times_every_optimization_synchronous_and_off_the_lock():
    cov = (np.eye(6) * 1e-4).tolist()
    session = Session(Backend(BackendConfig(keyframe_distance=0.0, keyframe_angle=0.0)),
                      parse_frame_id_stamp)
    for k in range(6):
        session.odometry(1_000_000_000 + k * 100_000_000, [0.3 * k, 0, 0, 0, 0, 0, 1], cov)
    assert session.optimize_now(force=True) is not None
    session.odometry(2_000_000_000, [2.0, 0, 0, 0, 0, 0, 1], cov)
    prepared = session.prepare_optimization(force=True)
    session.apply_optimization(prepared, run_optimization(prepared.snapshot))
    run_ms = session.stats()["optimization_run_ms"]
    assert run_ms["count"] == 2 and run_ms["max_ms"] > 0.0
    assert run_ms["total_ms"] >= run_ms["max_ms"] >= run_ms["p95_ms"] >= run_ms["p50_ms"] > 0.0
    assert "wall p50" in _run_times(run_ms) and _run_times(RunTimes().as_dict()) == ""
