"""Bad input catalogue: every case goes through the back-end and must leave it unchanged.

Each case asserts the specific rejection reason (and counter), and that the graph arrays,
the keyframe poses and stamps, the map -> odom transform and the closure queue are the same
before and after.  Cases about message fields go through ``msg_adapters`` first, as the node
does, then reach the back-end (as ``Backend.count_rejected_*`` when the adapter refuses the
message, or with the raw values, as the bag replay's fast decoder hands them over).
"""

from __future__ import annotations

import contextlib
import copy
import logging
from collections.abc import Callable, Iterator

import numpy as np
import pytest

import msg_adapters as ma
from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.closures.anchoring import ANCHOR_HORIZON_NS
from graph_slam_backend.geometry import pose_to_pose7, se2, se3
from graph_slam_backend.noise.information import embed_2d
from graph_slam_backend.params.config import BackendConfig

T0 = 1_700_000_000_000_000_000
DT = 50_000_000  # 20 Hz
N = 160  # odometry messages in the prepared run
DIMS = [2, 3]
DENORMAL = 5e-324
TYPES = ma.RosbagsTypes()


# ----------------------------------------------------------------------------- set-up
def trajectory(n: int, dim: int) -> np.ndarray:
    t = np.arange(n) * DT / 1e9
    if dim == 2:
        return np.stack([3.0 * np.sin(0.3 * t), 3.0 * (1 - np.cos(0.3 * t)),
                         se2.wrap_angle(0.3 * t)], -1)
    pos = np.stack([3.0 * np.sin(0.3 * t), 3.0 * (1 - np.cos(0.3 * t)), 0.05 * t], -1)
    rot = np.stack([0.05 * np.sin(t), 0.05 * np.cos(t), 0.3 * t], -1)
    return np.concatenate([pos, se3.from_rotation_vector(rot)], -1)


def between(a: np.ndarray, b: np.ndarray, dim: int) -> np.ndarray:
    return se2.between(a, b) if dim == 2 else se3.between(a, b)


def cov6(dim: int, sigma_t: float = 0.01, sigma_r: float = 0.005) -> np.ndarray:
    if dim == 2:
        return embed_2d(np.diag([sigma_t**2, sigma_t**2, sigma_r**2]))
    return np.diag([sigma_t**2] * 3 + [sigma_r**2] * 3)


def stamp(k: int) -> int:
    return T0 + k * DT


_PREPARED: dict[tuple, Backend] = {}


def prepared(dim: int, closure: bool = True, **overrides) -> Backend:
    """A back-end after N odometry messages and one optimized closure (a fresh copy)."""
    key = (dim, closure, tuple(sorted(overrides.items())))
    if key not in _PREPARED:
        b = Backend(BackendConfig(mode=f"{dim}d", **overrides))
        truth = trajectory(N, dim)
        for k in range(N):
            assert b.add_odometry(stamp(k), pose_to_pose7(truth[k], dim), cov6(dim)).accepted
        if closure:
            z = pose_to_pose7(between(truth[20], truth[150], dim), dim)
            assert b.add_loop_closure(stamp(20), stamp(150), z, cov6(dim, 0.05, 0.01)).accepted
        assert b.optimize_now().accepted
        _PREPARED[key] = b
    return copy.deepcopy(_PREPARED[key])


def state(b: Backend) -> dict[str, np.ndarray]:
    g = b.graph
    return {
        "poses": g.poses.copy(), "fixed": g.fixed.copy(), "edge_i": g.edge_i.copy(),
        "edge_j": g.edge_j.copy(), "measurements": g.measurements.copy(),
        "information": g.information.copy(), "edge_kind": g.edge_kind.copy(),
        "keyframe_poses": b.keyframe_poses(), "keyframe_stamps": b.keyframe_stamps(),
        "keyframe_odometry": b.keyframe_odometry_poses(), "map_to_odom": b.map_to_odom(),
        "pending": np.array([b.pending_closures]),
        "needs_optimization": np.array([b.needs_optimization]),
        "last_stamp": np.array([b.last_odometry_stamp]),
    }


def assert_unchanged(before: dict, after: dict) -> None:
    assert before.keys() == after.keys()
    for name in before:
        np.testing.assert_array_equal(before[name], after[name], err_msg=name)


@contextlib.contextmanager
def rejected_without_change(b: Backend, kind: str, reason: str, caplog) -> Iterator[None]:
    """Around one bad message: it is rejected for ``reason`` and changes nothing.

    After the block, a warning naming ``(reason)`` was logged, the back-end state is
    unchanged, and of the ``kind`` counters (``"odometry"`` or ``"closures"``)
    ``received`` and ``rejected_<reason>`` went up by one, ``accepted`` not at all.
    """
    before = state(b)
    counters = b.counters
    with caplog.at_level(logging.WARNING, logger="graph_slam_backend.backend.facade"):
        yield
    assert any(f"({reason})" in r.getMessage() for r in caplog.records)
    assert_unchanged(before, state(b))
    after = b.counters
    rejected = f"{kind}_rejected_{reason}"
    assert after[rejected] == counters.get(rejected, 0) + 1
    assert after[f"{kind}_received"] == counters[f"{kind}_received"] + 1
    assert after[f"{kind}_accepted"] == counters[f"{kind}_accepted"]


def next_odometry(dim: int) -> tuple[int, np.ndarray, np.ndarray]:
    """A valid next message: stamp, pose7, cov6."""
    return stamp(N), pose_to_pose7(trajectory(N + 1, dim)[N], dim), cov6(dim)


def closure_z(dim: int, i: int, j: int) -> np.ndarray:
    truth = trajectory(N, dim)
    return pose_to_pose7(between(truth[i], truth[j], dim), dim)


# ----------------------------------------------------------------------------- odometry
def _pose(change: Callable[[np.ndarray], None]) -> Callable[[int], tuple]:
    def make(dim: int) -> tuple:
        t, p, c = next_odometry(dim)
        change(p)
        return (t, p, c), {}
    return make


def _cov(change: Callable[[np.ndarray, int], None]) -> Callable[[int], tuple]:
    def make(dim: int) -> tuple:
        t, p, c = next_odometry(dim)
        c = c.copy()
        change(c, dim)
        return (t, p, c), {}
    return make


def _set(index, value):
    def change(a, *_):
        a[index] = value
    return change


def _quat(q):
    def change(p):
        p[3:] = q
    return change


def _asymmetric(c, dim):
    c[0, 1] = 1e-5  # c[1, 0] stays 0


def _not_psd(c, dim):
    c[0, 1] = c[1, 0] = 1.0  # correlation far above 1


def _stamped(offset_k: float) -> Callable[[int], tuple]:
    def make(dim: int) -> tuple:
        t, p, c = next_odometry(dim)
        return (stamp(N - 1) + int(offset_k * DT), p, c), {}
    return make


def _at(t: int) -> Callable[[int], tuple]:
    def make(dim: int) -> tuple:
        _, p, c = next_odometry(dim)
        return (t, p, c), {}
    return make


def _frames(**kwargs) -> Callable[[int], tuple]:
    def make(dim: int) -> tuple:
        return next_odometry(dim), kwargs
    return make


def _duplicate(dim: int) -> tuple:
    truth = trajectory(N, dim)
    return (stamp(N - 1), pose_to_pose7(truth[N - 1], dim), cov6(dim)), {}


ODOMETRY_CASES = [
    # id, make(dim) -> (args, kwargs), reason, detail
    ("nan_position", _pose(_set(0, np.nan)), "invalid_pose", "non_finite"),
    ("inf_quaternion", _pose(_set(6, np.inf)), "invalid_pose", "non_finite"),
    ("zero_quaternion", _pose(_quat([0.0, 0.0, 0.0, 0.0])), "invalid_pose", "zero_quaternion"),
    ("denormal_quaternion", _pose(_quat([DENORMAL, 0.0, 0.0, DENORMAL])), "invalid_pose",
     "zero_quaternion"),
    ("non_unit_quaternion", _pose(_quat([0.0, 0.0, 0.6, 1.6])), "invalid_pose",
     "non_unit_quaternion"),
    ("enormous_translation", _pose(_set(0, 1e12)), "invalid_pose", "translation_too_large"),
    ("huge_translation_1e300", _pose(_set(1, -1e300)), "invalid_pose", "translation_too_large"),
    ("nan_covariance", _cov(_set((0, 0), np.nan)), "non_finite", None),
    ("inf_covariance_unused_axis", _cov(_set((2, 2), np.inf)), "non_finite", None),
    ("nan_covariance_cross_term", _cov(_set((3, 4), np.nan)), "non_finite", None),
    ("asymmetric_covariance", _cov(_asymmetric), "not_symmetric", None),
    ("covariance_not_psd", _cov(_not_psd), "not_positive_semidefinite", None),
    ("negative_variance", _cov(_set((1, 1), -1e-4)), "negative_variance", None),
    ("covariance_35_values", lambda dim: ((*next_odometry(dim)[:2], np.zeros(35)), {}),
     "bad_shape", None),
    ("stamp_backwards", _stamped(-0.5), "out_of_order", None),
    ("stamp_far_backwards", _at(T0 - 10 * DT), "out_of_order", None),
    ("duplicated_message", _duplicate, "duplicate_stamp", None),
    ("zero_stamp", _at(0), "zero_stamp", None),
    ("negative_stamp", _at(-5), "negative_stamp", None),
    ("foreign_frame_id", _frames(frame_id="world"), "bad_frame", None),
    ("leading_slash_frame_id", _frames(frame_id="/odom"), "bad_frame", None),
    ("empty_frame_id", _frames(frame_id=""), "bad_frame", None),
    ("foreign_child_frame_id", _frames(frame_id="odom", child_frame_id="laser"), "bad_frame",
     None),
]


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize(("case", "make", "reason", "detail"), ODOMETRY_CASES,
                         ids=[c[0] for c in ODOMETRY_CASES])
def test_bad_odometry_is_rejected_and_changes_nothing(dim, case, make, reason, detail, caplog):
    b = prepared(dim)
    args, kwargs = make(dim)
    with rejected_without_change(b, "odometry", reason, caplog):
        out = b.add_odometry(*args, **kwargs)
        assert not out.accepted and out.reason == reason and out.detail == detail, out
    # the stream goes on: the valid message is taken afterwards
    assert b.add_odometry(*next_odometry(dim)).accepted


@pytest.mark.parametrize("dim", DIMS)
def test_fixed_mode_ignores_a_corrupt_covariance_but_not_a_corrupt_pose(dim):
    b = prepared(dim, odometry_covariance="fixed")
    t, p, _ = next_odometry(dim)
    assert b.add_odometry(t, p, np.full((6, 6), np.nan)).accepted
    before = state(b)
    bad = p.copy()
    bad[3:] = 0.0
    out = b.add_odometry(t + DT, bad, None)
    assert (out.reason, out.detail) == ("invalid_pose", "zero_quaternion")
    assert_unchanged(before, state(b))


@pytest.mark.parametrize("dim", DIMS)
def test_all_zero_odometry_covariance_default_or_reject(dim, caplog):
    b = prepared(dim)
    truth = trajectory(N + 40, dim)
    with caplog.at_level(logging.WARNING, logger="graph_slam_backend.backend.facade"):
        for k in range(N, N + 40):
            assert b.add_odometry(stamp(k), pose_to_pose7(truth[k], dim), np.zeros(36)).accepted
    assert sum("all zero" in r.getMessage() for r in caplog.records) == 1  # warned once
    assert b.counters["odometry_default_covariance"] >= 1
    r = prepared(dim, unknown_covariance_odometry="reject")
    before = state(r)
    out = r.add_odometry(stamp(N), pose_to_pose7(truth[N], dim), np.zeros((6, 6)))
    assert out.reason == "all_zero" and r.counters["odometry_rejected_all_zero"] == 1
    assert_unchanged(before, state(r))


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("unused", [9999.0, 1e10])
def test_large_variances_on_unused_axes_are_accepted(dim, unused):
    """2D: z, roll, pitch are unused; 3D: a huge z variance is clamped to max_variance."""
    b = Backend(BackendConfig(mode=f"{dim}d", keyframe_distance=0.0))
    truth = trajectory(3, dim)
    c = cov6(dim)
    for axis in ((2, 3, 4) if dim == 2 else (2, 3)):  # 3D: z and roll unknown
        c[axis, axis] = unused
    for k in range(3):
        assert b.add_odometry(stamp(k), pose_to_pose7(truth[k], dim), c).accepted
    info = b.graph.information[-1]
    assert np.isfinite(info).all() and np.linalg.eigvalsh(info).min() > 0
    if dim == 3:  # information of z = 1 / variance, clamped to max_variance
        assert info[2, 2] == pytest.approx(1.0 / min(unused, b.config.max_variance), rel=1e-3)


@pytest.mark.parametrize("dim", DIMS)
def test_near_unit_quaternion_is_normalized(dim):
    b = prepared(dim)
    t, p, c = next_odometry(dim)
    p[3:] *= 1.005
    assert b.add_odometry(t, p, c).accepted


# ----------------------------------------------------------------------------- closures
def _closure(i: int = 30, j: int = 140, **changes) -> Callable[[int], tuple]:
    def make(dim: int) -> tuple:
        z = closure_z(dim, i, j)
        c = cov6(dim, 0.05, 0.01)
        kwargs = {}
        for name, value in changes.items():
            if name == "pose":
                value(z)
            elif name == "cov":
                c = c.copy()
                value(c, dim)
            elif name == "cov_value":
                c = value
            else:
                kwargs[name] = value
        return (stamp(i) if i is not None else 0, stamp(j), z, c), kwargs
    return make


def _stamps(ti: int, tj: int) -> Callable[[int], tuple]:
    def make(dim: int) -> tuple:
        return (ti, tj, closure_z(dim, 30, 140), cov6(dim, 0.05, 0.01)), {}
    return make


CLOSURE_CASES = [
    ("nan_relative_pose", _closure(pose=_set(1, np.nan)), "invalid_pose", "non_finite"),
    ("inf_relative_quaternion", _closure(pose=_set(3, -np.inf)), "invalid_pose", "non_finite"),
    ("zero_quaternion", _closure(pose=_quat([0.0, 0.0, 0.0, 0.0])), "invalid_pose",
     "zero_quaternion"),
    ("denormal_quaternion", _closure(pose=_quat([0.0, DENORMAL, 0.0, 0.0])), "invalid_pose",
     "zero_quaternion"),
    ("non_unit_quaternion", _closure(pose=_quat([0.5, 0.5, 0.5, 0.8])), "invalid_pose",
     "non_unit_quaternion"),
    ("enormous_translation", _closure(pose=_set(2, 3e7)), "invalid_pose",
     "translation_too_large"),
    ("nan_covariance", _closure(cov=_set((5, 5), np.nan)), "non_finite", None),
    ("inf_covariance_unused_axis", _closure(cov=_set((3, 3), np.inf)), "non_finite", None),
    ("all_zero_covariance", _closure(cov_value=np.zeros(36)), "all_zero", None),
    ("missing_covariance", _closure(cov_value=None), "all_zero", None),
    ("asymmetric_covariance", _closure(cov=_asymmetric), "not_symmetric", None),
    ("covariance_not_pd", _closure(cov=_not_psd), "not_positive_semidefinite", None),
    ("covariance_wrong_shape", _closure(cov_value=np.zeros(30)), "bad_shape", None),
    ("negative_variance", _closure(cov=_set((0, 0), -1.0)), "negative_variance", None),
    ("stamps_reversed", _stamps(stamp(140), stamp(30)), "stamp_order", None),
    ("stamps_equal", _stamps(stamp(100), stamp(100)), "stamp_order", None),
    ("zero_stamp_i", _stamps(0, stamp(140)), "zero_stamp", None),
    ("zero_stamps", _stamps(0, 0), "zero_stamp", None),
    ("negative_stamp_i", _stamps(-DT, stamp(140)), "negative_stamp", None),
    ("before_first_odometry", _stamps(T0 - 100 * DT, stamp(140)), "unknown_stamp", None),
    ("far_future", _stamps(stamp(30), stamp(N) + 3600 * 10**9), "future_stamp", None),
    ("far_past_and_future", _stamps(T0 - 10**12, T0 + 10**15), "unknown_stamp", None),
    ("self_loop", "self_loop", "self_loop", None),
    ("foreign_frame_id", _closure(frame_id="camera"), "bad_frame", None),
    ("duplicate_of_accepted", _stamps(stamp(20), stamp(150)), "duplicate", None),
]


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize(("case", "make", "reason", "detail"), CLOSURE_CASES,
                         ids=[c[0] for c in CLOSURE_CASES])
def test_bad_closure_is_rejected_and_changes_nothing(dim, case, make, reason, detail, caplog):
    b = prepared(dim)
    if make == "self_loop":  # both stamps nearest to the last keyframe
        last = int(b.keyframe_stamps()[-1])
        make = _stamps(last, last + DT)
    args, kwargs = make(dim)
    with rejected_without_change(b, "closures", reason, caplog):
        out = b.add_loop_closure(*args, **kwargs)
        assert out.status == "rejected" and out.reason == reason and out.detail == detail, out
    assert b.optimize_now().closures_rejected == 0


@pytest.mark.parametrize("dim", DIMS)
def test_closure_older_than_the_history_is_rejected(dim):
    b = prepared(dim, closure=False, odometry_history_size=50)
    kf = set(b.keyframe_stamps().tolist())
    old = next(stamp(k) for k in range(5, 100) if stamp(k) not in kf)
    before = state(b)
    out = b.add_loop_closure(old, stamp(150), closure_z(dim, (old - T0) // DT, 150),
                             cov6(dim, 0.05, 0.01))
    assert out.reason == "too_old" and b.counters["closures_rejected_too_old"] == 1
    assert_unchanged(before, state(b))


@pytest.mark.parametrize("dim", DIMS)
def test_closure_slightly_in_the_future_waits_then_goes_in(dim):
    b = prepared(dim)
    truth = trajectory(N + 40, dim)
    before = state(b)
    z = pose_to_pose7(between(truth[60], truth[N + 30], dim), dim)
    out = b.add_loop_closure(stamp(60), stamp(N + 30), z, cov6(dim, 0.05, 0.01))
    assert out.status == "queued" and b.pending_closures == 1
    after = state(b)
    assert after.pop("pending")[0] == 1
    before.pop("pending")
    assert_unchanged(before, after)
    # the same closure again while it waits: a duplicate
    assert b.add_loop_closure(stamp(60), stamp(N + 30), z, cov6(dim, 0.05, 0.01)).reason \
        == "duplicate"
    added = [b.add_odometry(stamp(k), pose_to_pose7(truth[k], dim), cov6(dim)).closures_added
             for k in range(N, N + 40)]
    # in once covered and its anchor settled (a keyframe at or after its newer stamp, or
    # ANCHOR_HORIZON_NS of odometry past it: closure_anchoring)
    assert sum(added) == 1 and b.pending_closures == 0
    assert 30 <= added.index(1) <= 30 + ANCHOR_HORIZON_NS // DT
    assert b.optimize_now().closures_rejected == 0


@pytest.mark.parametrize("dim", DIMS)
def test_closure_queued_before_any_odometry_expires_if_too_far_ahead(dim):
    b = Backend(BackendConfig(mode=f"{dim}d", closure_future_seconds=5.0))
    truth = trajectory(20, dim)
    z = pose_to_pose7(between(truth[0], truth[19], dim), dim)
    assert b.add_loop_closure(stamp(1), stamp(1) + 60 * 10**9, z, cov6(dim)).status == "queued"
    assert b.add_loop_closure(stamp(2), stamp(19), z, cov6(dim)).status == "queued"
    out = b.add_odometry(stamp(0), pose_to_pose7(truth[0], dim), cov6(dim))
    assert out.accepted and b.pending_closures == 1
    assert b.counters["closures_rejected_future_stamp"] == 1
    assert b.graph.num_edges == 0


@pytest.mark.parametrize("dim", DIMS)
def test_closure_large_variances_on_unused_axes_are_accepted(dim):
    b = prepared(dim)
    c = cov6(dim, 0.05, 0.01)
    for axis in ((2, 3, 4) if dim == 2 else (2, 3)):  # 3D: z and roll unknown
        c[axis, axis] = 1e10
    out = b.add_loop_closure(stamp(40), stamp(130), closure_z(dim, 40, 130), c)
    assert out.accepted
    assert np.isfinite(b.graph.information[out.edge]).all()
    assert b.optimize_now().closures_rejected == 0


COVARIANCE_CASES = [
    ("nan", _set((0, 0), np.nan)),
    ("inf_unused_axis", _set((3, 3), np.inf)),
    ("asymmetric", _asymmetric),
    ("not_psd", _not_psd),
    ("negative_variance", _set((1, 1), -1e-4)),
]


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize(("case", "change"), COVARIANCE_CASES,
                         ids=[c[0] for c in COVARIANCE_CASES])
def test_closure_and_odometry_covariances_get_the_same_verdict(dim, case, change):
    """Both input paths run the one covariance validator: same input, same reason."""
    b = prepared(dim)
    t, p, c = next_odometry(dim)
    c = c.copy()
    change(c, dim)
    odometry = b.add_odometry(t, p, c)
    closure = b.add_loop_closure(stamp(30), stamp(140), closure_z(dim, 30, 140), c)
    assert not odometry.accepted and closure.status == "rejected"
    assert closure.reason == odometry.reason
    for shape in (np.zeros(35), np.zeros((5, 7))):
        assert b.add_odometry(t, p, shape).reason == "bad_shape"
        assert b.add_loop_closure(stamp(30), stamp(140), closure_z(dim, 30, 140),
                                  shape).reason == "bad_shape"


# ----------------------------------------------------------------------------- messages
def node_odometry(b: Backend, msg) -> object:
    """What the node does with an odometry message (adapter first, then the back-end)."""
    try:
        t, frame, child, pose7, c = ma.odometry_to_arrays(msg)
    except ma.InvalidPoseError as exc:
        return b.count_rejected_odometry("invalid_pose", str(exc), exc.reason)
    return b.add_odometry(t, pose7, c, frame, child)


def node_closure(b: Backend, msg) -> object:
    """What the node does with a loop closure message (stamp_i in header.frame_id)."""
    try:
        t_j, frame, pose7, c = ma.pose_with_covariance_to_arrays(msg)
    except ma.InvalidPoseError as exc:
        return b.count_rejected_closure("invalid_pose", str(exc), exc.reason)
    try:
        t_i = ma.parse_frame_id_stamp(frame)
    except ValueError as exc:
        return b.count_rejected_closure("bad_frame_id_stamp", str(exc))
    return b.add_loop_closure(t_i, t_j, pose7, c)


QUATERNION_CASES = [
    ("nan", [np.nan, 0.0, 0.0, 1.0], "non_finite"),
    ("zero", [0.0, 0.0, 0.0, 0.0], "zero_quaternion"),
    ("denormal", [DENORMAL, DENORMAL, 0.0, 0.0], "zero_quaternion"),
    ("non_unit", [0.0, 0.0, 0.0, 3.0], "non_unit_quaternion"),
]


@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize(("case", "q", "detail"), QUATERNION_CASES,
                         ids=[c[0] for c in QUATERNION_CASES])
def test_bad_quaternion_in_messages_through_adapters_and_backend(dim, case, q, detail):
    b = prepared(dim)
    before = state(b)
    t, p, c = next_odometry(dim)
    p[3:] = q
    msg = ma.make_odometry(TYPES, t, "odom", "base_link", p, c)
    out = node_odometry(b, msg)
    assert (out.accepted, out.reason, out.detail) == (False, "invalid_pose", detail)
    # the raw values (bag replay's fast decoder) get the same verdict from the back-end
    raw = b.add_odometry(t, p, c, "odom", "base_link")
    assert (raw.reason, raw.detail) == ("invalid_pose", detail)
    closure = ma.make_pose_with_covariance_stamped(
        TYPES, stamp(140), ma.format_frame_id_stamp(stamp(30)), p, cov6(dim, 0.05, 0.01))
    out = node_closure(b, closure)
    assert (out.status, out.reason, out.detail) == ("rejected", "invalid_pose", detail)
    assert_unchanged(before, state(b))
    counters = b.counters
    assert counters["odometry_rejected_invalid_pose"] == 2
    assert counters["closures_rejected_invalid_pose"] == 1
    assert counters["odometry_received"] == N + 2 and counters["closures_received"] == 2


@pytest.mark.parametrize("frame_id", ["", "odom", "12.5e3", "-17.0", "17.0000000001", "١٢"])
def test_malformed_closure_frame_id_stamp(frame_id):
    b = prepared(2)
    before = state(b)
    msg = ma.make_pose_with_covariance_stamped(TYPES, stamp(140), frame_id,
                                               closure_z(2, 30, 140), cov6(2, 0.05, 0.01))
    out = node_closure(b, msg)
    assert out.status == "rejected" and out.reason == "bad_frame_id_stamp"
    assert b.counters["closures_rejected_bad_frame_id_stamp"] == 1
    assert_unchanged(before, state(b))


def test_valid_messages_through_adapters_are_accepted():
    b = prepared(3)
    t, p, c = next_odometry(3)
    assert node_odometry(b, ma.make_odometry(TYPES, t, "odom", "base_link", p, c)).accepted
    msg = ma.make_pose_with_covariance_stamped(
        TYPES, stamp(140), ma.format_frame_id_stamp(stamp(30)), closure_z(3, 30, 140),
        cov6(3, 0.05, 0.01))
    assert node_closure(b, msg).accepted
    wrong_frame = ma.make_odometry(TYPES, t + DT, "map", "base_link", p, c)
    assert node_odometry(b, wrong_frame).reason == "bad_frame"


def test_counters_cover_every_rejection_by_name():
    """The counters a log summary / replay JSON reads: received = accepted + rejected."""
    b = prepared(2)
    args, _ = _pose(_quat([0.0, 0.0, 0.0, 0.0]))(2)
    b.add_odometry(*args)
    b.add_odometry(*_at(0)(2)[0])
    b.add_loop_closure(*_stamps(0, stamp(140))(2)[0])
    b.add_loop_closure(*_stamps(stamp(20), stamp(150))(2)[0])
    c = b.counters
    rejected_odo = sum(v for k, v in c.items() if k.startswith("odometry_rejected_"))
    rejected_loop = sum(v for k, v in c.items() if k.startswith("closures_rejected_"))
    assert c["odometry_received"] == c["odometry_accepted"] + rejected_odo
    assert c["closures_received"] == c["closures_accepted"] + rejected_loop + b.pending_closures
    assert c["closures_rejected_inconsistent"] == 0  # always present, for the summaries
