"""Loop closures taken inside odometry runs give what they give between runs, bit for bit.

:meth:`Backend.add_prepared_inputs` takes a batch of odometry with the loop closures that
arrived among its messages; a run of common-path messages goes on past a closure that cannot
wait in the queue, the closure taken between the run's messages (the keyframes and history up
to its arrival in place).  Against one message at a time (``add_odometry`` /
``add_loop_closure`` in arrival order), on the faulty stream of the batched-intake tests
(rejections, clamps, a teleport, a clock reset, stamp jumps, closures taken at once and
waiting ones) and on a clean stream with a closure every few messages (most inside runs,
some rejected, duplicates among them): the graphs, keyframes, counters, queues, outcomes and
the intake's state are equal, also the session's counts and publications.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_odometry_run_intake import DT, T0, _close, assert_same_backend, feed_per_message, stream

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.closures import in_runs as closure_batch
from graph_slam_backend.backend.odometry import run_intake as batch_intake
from graph_slam_backend.geometry import group, pose_to_pose7
from graph_slam_backend.params.config import BackendConfig


def _segments(messages: list[dict], first: int, stop: int) -> list[tuple[int, int]]:
    """Runs ``[a, b)`` of consecutive messages with a covariance."""
    out, a = [], None
    for i in range(first, stop):
        if messages[i]["cov"] is None:
            if a is not None:
                out.append((a, i))
            a = None
        elif a is None:
            a = i
    if a is not None:
        out.append((a, stop))
    return out


def feed_inputs(b: Backend, messages: list[dict], closures: list, stretch: int) -> list:
    """The stream prepared a stretch at a time; its closures given with their positions.

    Outcomes in arrival order (a closure's after the message it followed), as
    :func:`feed_per_message` returns them.
    """
    after: dict[int, list] = {}
    for i, c in closures:
        after.setdefault(i, []).append(c)
    outcomes = []
    for first in range(0, len(messages), stretch):
        stop = min(first + stretch, len(messages))
        pieces = sorted(_segments(messages, first, stop)
                        + [(i, None) for i in range(first, stop) if messages[i]["cov"] is None])
        for a, z in pieces:
            if z is None:  # a message with an unknown covariance goes on its own
                m = messages[a]
                outcomes.append((a, 0, b.add_odometry(m["stamp"], m["pose7"], m["cov"],
                                                      m["frame"])))
                outcomes.extend((a, 1 + k, _close(b, c)) for k, c in enumerate(after.get(a, [])))
                continue
            part = messages[a:z]
            batch = b.prepare_odometry_batch(
                [m["stamp"] for m in part], np.array([m["pose7"] for m in part]),
                np.array([m["cov"] for m in part]), [m["frame"] for m in part])
            arrived = [(i + 1 - a, c) for i in range(a, z) for c in after.get(i, [])]
            odometry, closed = b.add_prepared_inputs(
                batch, [(p, int(c[1]), c[0], c[2], c[3]) for p, c in arrived])
            outcomes.extend((a + k, 0, o) for k, o in enumerate(odometry))
            seen: dict[int, int] = {}
            for (p, _), o in zip(arrived, closed, strict=True):
                seen[p] = seen.get(p, 0) + 1
                outcomes.append((a + p - 1, seen[p], o))
    return [o for _, _, o in sorted(outcomes, key=lambda t: (t[0], t[1]))]


def clean_stream(dim: int, n: int = 600, every: int = 7, seed: int = 3) -> tuple[list, list]:
    """Odometry at 20 Hz with no fault, a closure after every ``every`` messages.

    Most closures' newer stamps are a few messages back (taken inside the runs), some are
    ahead of the odometry (they wait), some repeat an earlier pair (duplicates), a few have
    a bad covariance (rejected).
    """
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0.0, 0.03, n))
    x, y = np.cumsum(0.06 * np.cos(yaw)), np.cumsum(0.06 * np.sin(yaw))
    if dim == 2:
        poses = np.stack([x, y, np.angle(np.exp(1j * yaw))], -1)
    else:
        from graph_slam_backend.geometry import se3

        poses = np.concatenate([np.stack([x, y, 0.0 * x], -1),
                                se3.from_rotation_vector(np.stack([0 * yaw, 0 * yaw, yaw], -1))],
                               -1)
    stamps = T0 + DT * np.arange(n, dtype=np.int64)
    cov = (np.diag([1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5])).reshape(-1)
    messages = [dict(stamp=int(stamps[i]), pose7=pose_to_pose7(poses[i], dim), cov=cov.copy(),
                     frame=None) for i in range(n)]
    g, closures = group(dim), []
    for c, i in enumerate(range(30, n - 3, every)):
        j = i + 2 if c % 9 == 4 else i - int(rng.integers(0, 25))
        k = int(rng.integers(0, max(1, j - 20)))
        if c % 11 == 7 and closures:  # the same pair again
            closures.append((i, closures[-1][1]))
            continue
        z = pose_to_pose7(g.between(poses[k], poses[j]), dim)
        ccov = np.diag([0.01, 0.01, 0.01, 0.001, 0.001, 0.001]).reshape(-1)
        if c % 13 == 5:
            ccov = -ccov
        closures.append((i, (int(stamps[j]), str(int(stamps[k])), z, ccov)))
    return messages, closures


def assert_same_book(a: Backend, b: Backend) -> None:
    """:func:`assert_same_backend` and the closure book's own state (inverted hypotheses too)."""
    assert_same_backend(a, b)
    ca, cb = a._closures, b._closures
    assert ca.keys == cb.keys and ca.unverified == cb.unverified
    assert ca.edge_stamps == cb.edge_stamps
    assert sorted(ca.inverted) == sorted(cb.inverted)
    for edge, z in ca.inverted.items():
        assert np.array_equal(z, cb.inverted[edge]), edge


@pytest.fixture
def interleaved(monkeypatch):
    """Count the closures taken between the messages of a run (one entry per such run).

    ``interleaved.planned``: how many of them went in as planned by the vectorised path.
    """
    calls = Calls()
    original = batch_intake.BatchedOdometryIntake._interleave
    insert = closure_batch.insert_planned

    def spy(self, batch, i, end, made, closures):
        before = len(closures.outcomes)
        out = original(self, batch, i, end, made, closures)
        calls.append(len(closures.outcomes) - before)
        return out

    def planned(book, plan):
        calls.planned += 1
        return insert(book, plan)

    monkeypatch.setattr(batch_intake.BatchedOdometryIntake, "_interleave", spy)
    monkeypatch.setattr(closure_batch, "insert_planned", planned)
    return calls


class Calls(list):
    planned = 0


@pytest.mark.parametrize("mode", ["2d", "3d"])
@pytest.mark.parametrize("stretch", [1, 37, 1000])
def test_closures_in_runs_of_a_faulty_stream_equal_per_message(mode, stretch, interleaved):
    config = BackendConfig(mode=mode)
    messages, closures = stream(config.dim)
    a, b = Backend(config), Backend(config)
    assert feed_per_message(a, messages, closures) == feed_inputs(b, messages, closures, stretch)
    assert a.counters["closures_accepted"] > 5 and a.counters["closures_queued"] > 0
    assert_same_book(a, b)
    if stretch > 1:
        assert interleaved and interleaved.planned > 0
    a.optimize_now()
    b.optimize_now()
    assert_same_backend(a, b)


@pytest.mark.parametrize("mode", ["2d", "3d"])
@pytest.mark.parametrize("stretch", [50, 1000])
def test_closures_in_runs_of_a_clean_stream_equal_per_message(mode, stretch, interleaved):
    config = BackendConfig(mode=mode)
    messages, closures = clean_stream(config.dim)
    a, b = Backend(config), Backend(config)
    expected = feed_per_message_all(a, messages, closures)
    assert expected == feed_inputs(b, messages, closures, stretch)
    counters = a.counters
    assert counters["closures_accepted"] > 40 and counters["closures_queued"] > 3
    assert counters["closures_rejected_duplicate"] > 3
    assert sum(v for k, v in counters.items() if k.startswith("closures_rejected_")) > 8
    assert_same_book(a, b)
    # most closures went in inside a run, several in the same run, most of them planned
    assert sum(interleaved) > counters["closures_received"] / 2
    assert max(interleaved) > 1
    assert interleaved.planned > sum(interleaved) / 2


def feed_per_message_all(b: Backend, messages: list[dict], closures: list) -> list:
    """:func:`feed_per_message` with any number of closures after a message."""
    after: dict[int, list] = {}
    for i, c in closures:
        after.setdefault(i, []).append(c)
    outcomes = []
    for i, m in enumerate(messages):
        outcomes.append(b.add_odometry(m["stamp"], m["pose7"], m["cov"], m["frame"]))
        outcomes.extend(_close(b, c) for c in after.get(i, []))
    return outcomes


def test_session_with_closures_in_runs_publishes_as_one_at_a_time():
    """paced_inputs_batch: the session's counts, marks and due outputs of the replay's loop."""
    from graph_slam_backend.session.driver import Session
    from graph_slam_backend.session.replay_feed import paced_inputs_batch

    config = BackendConfig(mode="2d")
    messages, closures = clean_stream(2, n=500, every=5)
    after: dict[int, list] = {}
    for i, c in closures:
        after.setdefault(i, []).append(c)
    rng = np.random.default_rng(11)
    arrivals = np.maximum.accumulate(
        np.arange(len(messages)) * 30_000_000 + rng.integers(0, 5_000_000, len(messages)))
    arrivals = arrivals.tolist()
    closure_arrival = {}

    one = Session(Backend(config), int)
    expected = []
    for i, m in enumerate(messages):  # the replay's loop, one message at a time
        one.odometry(m["stamp"], m["pose7"], m["cov"], m["frame"])
        if one.outputs_due(arrivals[i]):
            expected.append((arrivals[i], one.take_outputs()))
            one.published(arrivals[i])
        for k, (stamp_j, frame, z, cov) in enumerate(after.get(i, [])):
            at = arrivals[i] + 20_000_000 + k  # before the next message
            closure_arrival[(i, k)] = at
            one.loop_closure(stamp_j, frame, z, cov)
            if one.outputs_due(at):
                expected.append((at, one.take_outputs()))
                one.published(at)

    bulk = Session(Backend(config), int)
    got = []
    for a in range(0, len(messages), 60):
        part = messages[a:a + 60]
        batch = bulk.backend.prepare_odometry_batch(
            [m["stamp"] for m in part], np.array([m["pose7"] for m in part]),
            np.array([m["cov"] for m in part]), [m["frame"] for m in part])
        inputs = [(i + 1 - a, int(c[1]), c[0], c[2], c[3], closure_arrival[(i, k)])
                  for i in range(a, a + len(part)) for k, c in enumerate(after.get(i, []))]
        _, _, pubs = paced_inputs_batch(bulk, [m["stamp"] for m in part], batch,
                                        arrivals[a:a + len(part)], inputs)
        got.extend((arrivals[a + i] if i >= 0 else inputs[-1 - i][5], due) for i, due in pubs)
    assert got == expected
    assert sum(1 for at, _ in expected if at not in arrivals) > 5  # after closures too
    assert one.counters() == bulk.counters()
    assert one.pending == bulk.pending
    assert_same_book(one.backend, bulk.backend)
