"""Live parameters: ``Backend.apply_config`` / ``Session.apply_config`` on a running back-end.

The strong check: for every live field, a back-end (and its session) given a changed value
with ``Session.apply_config`` holds exactly the state of one built with that value, down
to every attribute of every part (so a part that caches a value derived from the
configuration and is not re-derived fails here), and keeps its graph while doing so.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import Any

import numpy as np
import pytest

from graph_slam_backend.backend import Backend
from graph_slam_backend.params.config import BackendConfig, ConfigError
from graph_slam_backend.params.live_config import (
    check_live_change,
    read_only_fields,
)
from graph_slam_backend.params.parameter_table import parameter_descriptors
from graph_slam_backend.session.driver import Session
from msg_adapters import parse_frame_id_stamp

FIELDS = {f.name: f for f in dataclasses.fields(BackendConfig)}
LIVE = sorted(set(FIELDS) - read_only_fields())
EXPECTED_READ_ONLY = {"map_frame", "odom_frame", "base_frame", "mode", "odometry_covariance",
                      "odometry_history_seconds", "odometry_history_size", "resume_odometry",
                      "graph_file", "reset_archives"}


def other_value(name: str, value: Any) -> Any:
    """A valid value of field ``name`` that differs from ``value``."""
    choices = FIELDS[name].metadata.get("choices")
    if isinstance(value, bool):
        return not value
    if choices is not None:
        return next(c for c in choices if c != value)
    if isinstance(value, str):
        return value + "_other.g2o"
    if isinstance(value, list):
        return [2.0 * v for v in value]
    if isinstance(value, int):
        return value + 2
    if math.isinf(value):
        return 5.0
    return 2.0 * value if value else 1.0


def assert_same_state(a: Any, b: Any, path: str = "", seen: set | None = None) -> None:
    """Recursively compare two object graphs (attributes, containers, arrays)."""
    seen = set() if seen is None else seen
    if a is b or (id(a), id(b)) in seen:
        return
    seen.add((id(a), id(b)))
    assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
    if isinstance(a, np.ndarray):
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), path
    elif isinstance(a, deque):
        assert a.maxlen == b.maxlen, f"{path}: maxlen {a.maxlen} != {b.maxlen}"
        assert_same_state(list(a), list(b), path, seen)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_state(x, y, f"{path}[{k}]", seen)
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same_state(a[key], b[key], f"{path}[{key!r}]", seen)
    elif callable(a) and not hasattr(a, "__dict__"):
        assert getattr(a, "__qualname__", a) == getattr(b, "__qualname__", b), path
    elif hasattr(a, "__dict__") or hasattr(a, "__slots__"):
        names = set(getattr(a, "__dict__", {})) | set(getattr(a, "__slots__", ()))
        for name in sorted(names):
            assert_same_state(getattr(a, name), getattr(b, name), f"{path}.{name}", seen)
    else:
        assert a == b or (a != a and b != b), f"{path}: {a!r} != {b!r}"


def session_for(config: BackendConfig) -> Session:
    return Session(Backend(config), parse_frame_id_stamp)


def test_the_read_only_fields_are_the_documented_ones() -> None:
    assert read_only_fields() == EXPECTED_READ_ONLY
    for d in parameter_descriptors():
        assert ("Read-only" in d.description) == (d.name in EXPECTED_READ_ONLY), d.name


@pytest.mark.parametrize("mode", ["2d", "3d"])
@pytest.mark.parametrize("name", LIVE)
def test_a_live_change_equals_a_fresh_back_end(name: str, mode: str) -> None:
    base = BackendConfig(mode=mode)
    changed = base.replace(**{name: other_value(name, getattr(base, name))})
    session = session_for(base)
    assert session.apply_config(changed) == {name}
    assert_same_state(session, session_for(changed), "session")


@pytest.mark.parametrize("name", sorted(EXPECTED_READ_ONLY))
def test_a_read_only_change_is_refused_and_changes_nothing(name: str) -> None:
    base = BackendConfig()
    value = other_value(name, getattr(base, name))
    if FIELDS[name].metadata.get("kind") == "frame":
        value = "frame_other"
    changed = base.replace(**{name: value})
    session = session_for(base)
    with pytest.raises(ConfigError, match=name):
        session.apply_config(changed)
    assert_same_state(session, session_for(base), "session")
    with pytest.raises(ConfigError, match="read-only"):
        check_live_change(base, changed)


def odometry(backend: Backend, n: int, step: float, t0: int = 0) -> None:
    for k in range(n):
        stamp = 1_000_000_000 + (t0 + k) * 100_000_000
        outcome = backend.add_odometry(stamp, ((t0 + k) * step, 0, 0, 0, 0, 0, 1),
                                       np.eye(6) * 1e-4)
        assert outcome.accepted, outcome


def test_keyframe_distance_applies_to_the_next_keyframes_and_keeps_the_graph() -> None:
    backend = Backend(BackendConfig(keyframe_distance=0.45))
    odometry(backend, 21, 0.1)  # 2 m in 0.1 m steps: a keyframe every 5th message
    assert backend.num_keyframes == 5
    poses, edges = backend.keyframe_poses(), backend.graph.num_edges
    backend.apply_config(backend.config.replace(keyframe_distance=0.15))
    np.testing.assert_array_equal(backend.keyframe_poses()[:5], poses)
    assert backend.graph.num_edges >= edges
    odometry(backend, 20, 0.1, t0=21)  # 2 m more: a keyframe every 2nd message
    assert backend.num_keyframes == 5 + 10
    summary = backend.optimize_now()
    assert summary.accepted, summary


def test_rejected_closures_kept_shrinks_to_the_newest() -> None:
    backend = Backend(BackendConfig(keyframe_distance=0.0, rejected_closures_kept=5))
    odometry(backend, 5, 0.1)
    for k in range(4):  # all-zero covariance: rejected ('reject' policy)
        stamp_i, stamp_j = 1_000_000_000, 1_100_000_000 + k * 100_000_000
        backend.add_loop_closure(stamp_i, stamp_j, (0, 0, 0, 0, 0, 0, 1), np.zeros((6, 6)))
    kept = backend.rejected_closures()
    assert len(kept) == 4
    backend.apply_config(backend.config.replace(rejected_closures_kept=2))
    assert backend.rejected_closures() == kept[-2:]


def test_paths_are_read_only_and_a_refusal_says_to_restart() -> None:
    """A path set at run time would let any domain participant choose what the node writes."""
    paths = {name for name, f in FIELDS.items() if f.metadata.get("kind") == "path"}
    assert paths == {"graph_file"}
    assert paths <= read_only_fields()
    base = BackendConfig()
    with pytest.raises(ConfigError, match="restart the node") as refused:
        check_live_change(base, base.replace(graph_file="/tmp/elsewhere.g2o"))
    assert str(refused.value).startswith("graph_file: read-only while the node runs")
    assert "-p graph_file:=" in str(refused.value)
