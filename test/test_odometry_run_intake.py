"""The batched odometry intake gives exactly what the per-message path gives.

One stream with every kind of message off the common path (rejections, a clamp, an unknown
covariance, a teleport and a spike, a clock reset, a confirmed and a contradicted stamp jump,
loop closures taken at once and waiting ones) goes through ``Backend.add_odometry`` one
message at a time and through ``Backend.add_odometry_batch`` in runs of random length
between the closures; the graphs (poses, edges, measurements, information, kinds), keyframes,
counters, outcomes and the intake's state must be equal bit for bit, also after an
optimization.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.odometry_history import OdometryHistory
from graph_slam_backend.geometry import group, pose_to_pose7
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.params.config import BackendConfig

T0 = 1_000_000_000_000  # 1000 s
DT = 50_000_000  # 20 Hz
N = 420


def _trajectory(dim: int, rng: np.random.Generator) -> np.ndarray:
    """Odometry poses (internal form) of a curvy walk at about 1 m/s, ``(N, 3|7)``."""
    yaw = np.cumsum(rng.normal(0.0, 0.04, N)) + 0.3 * np.sin(np.arange(N) / 40.0)
    step = 0.05 * (1.0 + 0.5 * np.sin(np.arange(N) / 25.0))
    x, y = np.cumsum(step * np.cos(yaw)), np.cumsum(step * np.sin(yaw))
    if dim == 2:
        return np.stack([x, y, np.angle(np.exp(1j * yaw))], -1)
    from graph_slam_backend.geometry import se3

    tilt = 0.05 * np.sin(np.arange(N) / 30.0)
    rotvec = np.stack([tilt, 0.5 * tilt, yaw], -1)
    return np.concatenate([np.stack([x, y, 0.1 * tilt], -1), se3.from_rotation_vector(rotvec)],
                          -1)


def _covariance(rng: np.random.Generator) -> np.ndarray:
    """A small correlated ROS 6x6 delta covariance, flat."""
    a = np.diag(rng.uniform(0.005, 0.02, 6)) + 0.002 * rng.normal(size=(6, 6))
    return (a @ a.T).reshape(-1)


def stream(dim: int, seed: int = 0) -> tuple[list[dict], list[tuple[int, tuple]]]:
    """Odometry messages with faults, and loop closures ``(after message i, closure)``."""
    rng = np.random.default_rng(seed)
    poses = _trajectory(dim, rng)
    stamps = T0 + DT * np.arange(N, dtype=np.int64)
    stamps[250:] -= 100 * 10**9  # a clock reset (confirmed)
    stamps[300:] += 200 * 10**9  # a forward stamp jump (confirmed: a gap)
    poses7 = pose_to_pose7(poses, dim)
    poses7[150:, 0] += 50.0  # a persistent teleport: a new segment
    messages = [dict(stamp=int(stamps[i]), pose7=poses7[i].copy(), cov=_covariance(rng),
                     frame=None) for i in range(N)]
    messages[200]["pose7"][1] += 40.0  # a spike, dropped
    messages[30]["pose7"][2] = np.nan
    messages[45]["cov"][0] = -1e-3
    messages[60]["cov"][1] += 1e-3  # not symmetric
    messages[70]["stamp"] = messages[68]["stamp"]  # out of order
    messages[80].update(stamp=messages[79]["stamp"], pose7=messages[79]["pose7"].copy())
    messages[90]["cov"] = np.zeros(36)  # unknown: the interval takes odometry_stddev
    messages[100]["cov"][0] = 1e8  # clamped to max_variance
    messages[120]["cov"] = None
    messages[130]["frame"] = "elsewhere"
    messages[340]["stamp"] += 1000 * 10**9  # a stamp jump contradicted by the next message
    messages[360]["cov"][2] = np.inf  # a non-finite entry on an unused 2D axis
    messages[380]["pose7"][3:] *= 1.5  # not a unit quaternion
    closures = []
    g = group(dim)
    for i in range(20, N - 5, 23):
        ahead = i % 3 == 0  # waits in the queue for a few messages
        j, k = (i + 3, i - 15) if ahead else (i - 2, i - 17)
        z = pose_to_pose7(g.between(poses[k], poses[j]), dim)
        closures.append((i, (messages[j]["stamp"], str(messages[k]["stamp"]), z,
                             _covariance(rng))))
    return messages, closures


def _close(b: Backend, closure: tuple) -> object:
    stamp_j, frame, z, cov = closure
    return b.add_loop_closure(int(frame), stamp_j, z, cov)


def feed_per_message(b: Backend, messages: list[dict], closures: list) -> list:
    """Every message through ``add_odometry``, the closures after their message."""
    after = dict(closures)
    outcomes = []
    for i, m in enumerate(messages):
        outcomes.append(b.add_odometry(m["stamp"], m["pose7"], m["cov"], m["frame"]))
        if i in after:
            outcomes.append(_close(b, after[i]))
    return outcomes


def _batch(b: Backend, part: list[dict]) -> list:
    if any(m["cov"] is None for m in part):  # a batch has one covariance array or none
        return [b.add_odometry(m["stamp"], m["pose7"], m["cov"], m["frame"]) for m in part]
    return b.add_odometry_batch([m["stamp"] for m in part], np.array([m["pose7"] for m in part]),
                                np.array([m["cov"] for m in part]), [m["frame"] for m in part])


def feed_batched(b: Backend, messages: list[dict], closures: list, seed: int = 1) -> list:
    """The same stream through ``add_odometry_batch``, in runs of random length."""
    rng = np.random.default_rng(seed)
    after = dict(closures)
    outcomes, start = [], 0
    for stop in [*sorted(after), len(messages) - 1]:
        while start <= stop:
            size = int(rng.integers(1, 40))
            outcomes.extend(_batch(b, messages[start:min(start + size, stop + 1)]))
            start = min(start + size, stop + 1)
        if stop in after:
            outcomes.append(_close(b, after[stop]))
    return outcomes


def assert_same_backend(a: Backend, b: Backend) -> None:
    """Graphs, keyframes, counters, queues and the intake state, bit for bit."""
    ga, gb = a.graph, b.graph
    for name in ("poses", "edge_i", "edge_j", "measurements", "information", "edge_kind"):
        x, y = getattr(ga, name), getattr(gb, name)
        assert x.shape == y.shape and np.array_equal(x, y), name
    assert np.array_equal(a.keyframe_stamps(), b.keyframe_stamps())
    assert np.array_equal(a.keyframe_odometry_poses(), b.keyframe_odometry_poses())
    assert a.counters == b.counters
    assert a.pending_closures == b.pending_closures
    assert a.loop_closure_stamps() == b.loop_closure_stamps()
    assert a.rejected_closures() == b.rejected_closures()
    assert a.last_odometry_stamp == b.last_odometry_stamp
    ia, ib = a._intake, b._intake
    assert np.array_equal(ia.rel, ib.rel) and np.array_equal(ia.last_pose, ib.last_pose)
    assert ia._last_sigmas == ib._last_sigmas
    assert np.array_equal(ia.interval.state()["sum"], ib.interval.state()["sum"])
    assert np.array_equal(a._intake._history.stamps, b._intake._history.stamps)
    assert np.array_equal(a._intake._history.poses, b._intake._history.poses)
    assert np.array_equal(a.map_to_odom(), b.map_to_odom())


CASES = [
    pytest.param(dict(mode="2d"), id="2d-delta"),
    pytest.param(dict(mode="3d"), id="3d-delta"),
    pytest.param(dict(mode="2d", odometry_covariance="fixed", keyframe_time=0.3), id="2d-fixed"),
]


@pytest.mark.parametrize("params", CASES)
def test_batched_intake_equals_per_message(params):
    config = BackendConfig(**params)
    messages, closures = stream(config.dim)
    a, b = Backend(config), Backend(config)
    out_a = feed_per_message(a, messages, closures)
    out_b = feed_batched(b, messages, closures)
    assert out_a == out_b
    counters = a.counters
    for name in ("odometry_rejected_invalid_pose", "odometry_rejected_out_of_order",
                 "odometry_rejected_duplicate_stamp", "odometry_rejected_bad_frame",
                 "odometry_rejected_teleport",
                 "odometry_rejected_stamp_jump", "odometry_segments_teleport",
                 "odometry_segments_clock_reset", "odometry_clock_resets", "closures_queued",
                 "closures_accepted", "odometry_held"):
        assert counters.get(name, 0) > 0, name  # the stream exercises every fallback
    if config.odometry_covariance == "delta":
        assert counters["odometry_rejected_not_symmetric"] == 1
        assert counters["odometry_rejected_negative_variance"] == 1
        assert counters["odometry_default_covariance"] > 0
        assert counters["odometry_rejected_non_finite"] == 1
    assert EdgeKind.SEGMENT_LINK in a.graph.edge_kind.tolist()
    assert_same_backend(a, b)
    a.optimize_now()
    b.optimize_now()
    assert_same_backend(a, b)
    # more messages after the optimization (keyframes re-based onto its estimate)
    end = messages[-1]["stamp"]
    more = [dict(m, stamp=end + DT * (k + 1)) for k, m in enumerate(messages[:60])]
    assert feed_per_message(a, more, []) == feed_batched(b, more, [])
    assert_same_backend(a, b)


def test_batched_intake_takes_most_messages_in_bulk(monkeypatch):
    """The batch path is used: on a clean stream few messages go one at a time."""
    config = BackendConfig(mode="2d")
    messages, _ = stream(2)
    clean = messages[:29]
    b = Backend(config)
    calls = []
    original = b.add_odometry
    monkeypatch.setattr(b, "add_odometry", lambda *a: calls.append(a) or original(*a))
    _batch(b, clean)
    assert len(calls) == 1  # only the first message: it makes the first keyframe
    assert b.counters["odometry_accepted"] == len(clean)
    assert b.num_keyframes > 3


@pytest.mark.parametrize("dim", [2, 3])
def test_closures_between_flushes_give_the_graph_of_a_flush_per_closure(dim):
    """Pending closures (no flush each) give the graph that flushing at every closure gives."""
    config = BackendConfig(mode=f"{dim}d")
    messages, closures = stream(dim)
    a, b = Backend(config), Backend(config)
    after = dict(closures)
    for i, m in enumerate(messages):
        for backend in (a, b):
            backend.add_odometry(m["stamp"], m["pose7"], m["cov"], m["frame"])
        if i in after:
            _close(b, after[i])
            if _close(a, after[i]).accepted:
                _ = a.graph  # flushes a's pending keyframes at every closure taken
        if i == 150:
            a.optimize_now()
            b.optimize_now()
    assert_same_backend(a, b)


@pytest.mark.parametrize("max_size", [0, 50])
def test_history_extend_equals_appends(max_size):
    one, bulk = OdometryHistory(3, max_size), OdometryHistory(3, max_size)
    stamps = T0 + DT * np.arange(5000, dtype=np.int64)
    poses = np.random.default_rng(2).normal(size=(5000, 3))
    for s, p in zip(stamps.tolist(), poses, strict=True):
        one.append(s, p)
    for a, z in ((0, 7), (7, 3000), (3000, 3001), (3001, 5000)):
        bulk.extend(stamps[a:z], poses[a:z])
    assert np.array_equal(one.stamps, bulk.stamps) and np.array_equal(one.poses, bulk.poses)
    assert one.nbytes == bulk.nbytes and one.evicted == bulk.evicted
    with pytest.raises(ValueError):
        bulk.extend(stamps[:2], poses[:2])  # not newer


def test_session_batch_counts_as_per_message():
    """A session fed in batches counts and marks outputs as one fed message by message."""
    from graph_slam_backend.session.driver import Session
    from graph_slam_backend.session.replay_feed import odometry_batch

    config = BackendConfig(mode="2d")
    messages, _ = stream(2)
    clean = [m for m in messages if m["cov"] is not None]
    one, bulk = Session(Backend(config), int), Session(Backend(config), int)
    due_one, due_bulk = [], []
    for m in clean:
        one.odometry(m["stamp"], m["pose7"], m["cov"], m["frame"])
        due_one.append(one.pending)
    odometry_batch(bulk, [m["stamp"] for m in clean], np.array([m["pose7"] for m in clean]),
                   np.array([m["cov"] for m in clean]), [m["frame"] for m in clean],
                   each=lambda i, outcome: due_bulk.append(bulk.pending))
    assert due_one == due_bulk
    assert one.counters() == bulk.counters()
    assert_same_backend(one.backend, bulk.backend)


def test_replay_in_runs_equals_replay_per_message(tmp_path):
    """Replay feeds odometry in runs (no output bag) or one by one (output bag, node outputs).

    The counters, keyframes, closures and publications are the same; the estimates agree to
    the solver's tolerance only, because the output bag's publications flush the pending
    keyframes at other moments (as before the batched intake).
    """
    from graph_slam_backend.bags.replay.replay import ReplayOptions, replay
    from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag

    graph, truth = simulate_source("manhattan", 61, seed=3)
    made = write_bag(graph, tmp_path / "bag", MakeBagConfig(rate_hz=20, node_period_s=1.0,
                                                            closure_delay_s=0.5, seed=3), truth)
    config = BackendConfig(mode="2d", optimization_period=20.0)
    runs = replay(made.path, config, options=ReplayOptions(quiet=True))
    single = replay(made.path, config, options=ReplayOptions(
        out_dir=tmp_path / "out", quiet=True, write_png=False))
    for key in ("counters", "keyframes", "closures", "messages_read"):
        assert runs.summary[key] == single.summary[key], key
    assert runs.summary["optimization"]["published"] == single.summary["optimization"][
        "published"]
    assert runs.summary["closures"]["accepted"] > 3
    a, b = runs.backend, single.backend
    assert a.counters == b.counters
    assert np.array_equal(a.keyframe_stamps(), b.keyframe_stamps())
    assert np.array_equal(a.graph.edge_kind, b.graph.edge_kind)
    assert np.allclose(a.keyframe_poses(), b.keyframe_poses(), rtol=0.0, atol=1e-6)
