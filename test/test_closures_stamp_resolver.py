"""The closure book's stamp resolver: a stamp's keyframe and odometry pose, or why not.

A straight 2D drive at 10 Hz with a 2 s hole in the odometry (longer than
``max_interpolation_gap``) and a history capped to its last 30 messages: keyframe stamps
are located exactly (even once the history dropped them), stamps between messages at the
interpolated pose, a stamp in the hole is ``no_pose`` (``in_gap``) and a stamp the history
dropped is ``too_old``; the book rejects the closures with the same reasons.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.backend import Backend, BackendConfig
from graph_slam_backend.backend.closures.stamp_resolver import Unlocated

COV = (np.eye(6) * 1e-3).ravel().tolist()
S = 1_000_000_000
DT = S // 10


def _pose7(x: float) -> list[float]:
    return [x, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


@pytest.fixture
def backend():
    b = Backend(BackendConfig(keyframe_distance=1.0, odometry_history_size=30))
    stamps = [1 + k * DT for k in range(40)] + [1 + (59 + k) * DT for k in range(20)]
    for t in stamps:
        b.add_odometry(t, _pose7((t - 1) / S), COV, "odom", "base_link")
    return b


def _resolver(b):
    return b._closures._resolver


def test_keyframe_stamps_are_exact_even_after_the_history_dropped_them(backend):
    store = backend._keyframes
    first = int(store.stamps.view()[0])
    located = _resolver(backend).locate(first, 0)
    assert located.keyframe == 0
    np.testing.assert_array_equal(located.pose, store.odometry.view()[0])


def test_a_stamp_between_messages_is_interpolated(backend):
    t = 1 + 70 * DT + DT // 2  # between two kept messages after the hole
    located = _resolver(backend).locate(t, 0)
    np.testing.assert_allclose(located.pose, [(t - 1) / S, 0.0, 0.0], atol=1e-12)
    stamps = backend._keyframes.stamps.view()
    assert located.keyframe == int(np.argmin(np.abs(stamps - t)))


def test_a_stamp_in_the_hole_has_no_pose_and_a_dropped_one_is_too_old(backend):
    resolver = _resolver(backend)
    with pytest.raises(Unlocated) as hole:
        resolver.locate(1 + 49 * DT, 0)
    assert hole.value.stage == Unlocated.NO_POSE and hole.value.cause.reason == "in_gap"
    assert hole.value.keyframe is not None
    with pytest.raises(Unlocated) as old:
        resolver.locate(1 + 5 * DT + DT // 2, 0)
    assert old.value.stage == Unlocated.TOO_OLD and old.value.oldest is not None


@pytest.mark.parametrize("stamp_i,reason", [(1 + 49 * DT, "in_gap"),
                                            (1 + 5 * DT + DT // 2, "too_old")])
def test_the_book_rejects_with_the_resolver_reasons(backend, stamp_i, reason):
    outcome = backend.add_loop_closure(stamp_i, 1 + 72 * DT, _pose7(0.0), COV)
    assert not outcome.accepted and outcome.reason == reason


def test_the_self_loop_is_reported_before_a_missing_pose(backend):
    """The checks' order: a closure whose stamps share a keyframe is a self loop, even
    when its older stamp also lies in the hole."""
    with pytest.raises(Unlocated):
        _resolver(backend).locate(1 + 49 * DT, 0)
    outcome = backend.add_loop_closure(1 + 49 * DT, 1 + 62 * DT, _pose7(0.0), COV)
    assert outcome.reason == "self_loop"
