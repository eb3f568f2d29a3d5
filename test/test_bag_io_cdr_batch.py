"""The batched odometry decode gives the reference decoder's values on the same bytes.

:func:`~graph_slam_backend.bags.bag_io.cdr_batch.decode_poses` against
:func:`~graph_slam_backend.bags.bag_io.cdr_codec.decode_pose_with_covariance`, message by message,
on
stretches that mix what a bag can hold: both pose types, other frame names (another length, or
the same length and other bytes), big-endian CDR, truncated and garbled payloads (also as the
first message), NaN / inf / huge values, stamps before 1970; and
:func:`~graph_slam_backend.bags.replay.replay_inputs.decode_stretch` against :func:`decode_input`
on a
stretch with closures and other topics.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.bags.bag_io import cdr_batch, jazzy_typestore
from graph_slam_backend.bags.bag_io.cdr_batch import decode_poses
from graph_slam_backend.bags.bag_io.cdr_codec import decode_pose_with_covariance
from graph_slam_backend.bags.replay.replay_inputs import decode_input, decode_stretch
from msg_adapters import RosbagsTypes, make_odometry, make_pose_with_covariance_stamped

ODOM = "nav_msgs/msg/Odometry"
PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"


def _message(types, msgtype, stamp, frame, child, rng, big=False, odd=False):
    pose, cov = rng.normal(size=7), rng.normal(size=36)
    if odd:
        pose[rng.integers(7)] = rng.choice([np.nan, np.inf, -np.inf, 1e308])
        cov[rng.integers(36)] = np.nan
    msg = make_odometry(types, stamp, frame, child, pose, cov) if msgtype == ODOM else \
        make_pose_with_covariance_stamped(types, stamp, frame, pose, cov)
    return bytes(types.typestore.serialize_cdr(msg, msgtype, little_endian=not big))


def _reference(datas, msgtype, store):
    out = []
    for data in datas:
        try:
            out.append(decode_pose_with_covariance(data, msgtype, store))
        except Exception as exc:
            out.append(exc)
    return out


def _assert_same(got, expected):
    assert len(got.stamps) == len(expected)
    for i, ref in enumerate(expected):
        if isinstance(ref, Exception):
            assert type(got.errors[i]) is type(ref) and str(got.errors[i]) == str(ref)
            continue
        assert i not in got.errors
        assert (got.stamps[i], got.frames[i], got.children[i]) == ref[:3]
        assert type(got.stamps[i]) is int
        np.testing.assert_array_equal(got.poses[i], ref[3])
        np.testing.assert_array_equal(got.covariances[i], ref[4])


def _stretch(types, msgtype, rng, first_broken=False):
    datas = []
    for _ in range(60):
        stamp = int(rng.integers(-(2**40), 2**50))
        frame, child = "odom", "base_link"
        kind = rng.integers(12)
        if kind == 0:
            frame = "odom_other"  # another length
        elif kind == 1:
            frame = "odox"  # same length, other bytes
        elif kind == 2 and msgtype == ODOM:
            child = "base_lank"
        data = _message(types, msgtype, stamp, frame, child, rng, big=kind == 3, odd=kind == 4)
        if kind == 5:
            data = data[:len(data) // 2]  # truncated
        elif kind == 6:
            data = data[:16] + b"\xff\xfe" + data[18:]  # not UTF-8 in the frame name
        elif kind == 7:
            data = data + b"\x00" * 8  # a longer tail (other length, same header)
        datas.append(data)
    if first_broken:
        datas[0] = datas[0][:20]
    return datas


@pytest.mark.parametrize("msgtype", [ODOM, PWC])
@pytest.mark.parametrize("seed", range(4))
def test_batch_equals_reference_on_the_same_bytes(msgtype, seed):
    types = RosbagsTypes(jazzy_typestore())
    store = types.typestore
    rng = np.random.default_rng(seed)
    for first_broken in (False, True):
        datas = _stretch(types, msgtype, rng, first_broken)
        expected = _reference(datas, msgtype, store)
        assert any(isinstance(e, Exception) for e in expected)
        _assert_same(decode_poses(datas, msgtype, store), expected)
        views = [memoryview(d) for d in datas]
        _assert_same(decode_poses(views, msgtype, store), expected)


def test_batch_of_alike_messages_and_edge_sizes(monkeypatch):
    types = RosbagsTypes(jazzy_typestore())
    store = types.typestore
    rng = np.random.default_rng(9)
    alike = [_message(types, ODOM, 10**9 * k + 7, "odom", "base_link", rng) for k in range(50)]
    alone = []

    def counted(data, *args):
        alone.append(data)
        return decode_pose_with_covariance(data, *args)

    monkeypatch.setattr(cdr_batch, "decode_pose_with_covariance", counted)
    for datas in (alike, alike[:1], [], alike[:2]):
        _assert_same(decode_poses(datas, ODOM, store), _reference(datas, ODOM, store))
    assert alone == alike[:1]  # one message alone; the others as columns
    other = "geometry_msgs/msg/PoseStamped"  # not a pose-with-covariance type: the reference
    got = decode_poses(alike[:3], other, store)
    assert set(got.errors) == {0, 1, 2}


def test_decode_stretch_equals_decode_input():
    types = RosbagsTypes(jazzy_typestore())
    store = types.typestore
    rng = np.random.default_rng(2)
    stretch = []
    for k in range(200):
        if k % 17 == 3:
            stretch.append(("loop_closure", PWC, k, _message(types, PWC, k, "12.5", None, rng)))
        elif k % 23 == 5:
            stretch.append(("ground_truth", PWC, k, b"\x00\x01\x00\x00garbage"))
        elif k % 31 == 7:
            stretch.append(("odometry", ODOM, k, b"\x00\x01\x00\x00short"))
        else:
            stretch.append(("odometry", ODOM, k,
                            _message(types, ODOM, k * 10**8, "odom", "base_link", rng)))
    inputs = {"odometry": "odometry", "loop_closure": "loop_closure"}
    for fast in (True, False):
        got = decode_stretch(stretch, inputs, store, fast)
        for (topic, msgtype, _, data), value in zip(stretch, got, strict=True):
            if topic not in inputs:
                assert value is None
                continue
            try:
                ref = decode_input(data, msgtype, store, fast)
            except Exception as exc:
                assert type(value) is type(exc) and str(value) == str(exc)
                continue
            assert value[:3] == ref[:3]
            np.testing.assert_array_equal(value[3], ref[3])
            np.testing.assert_array_equal(value[4], ref[4])


def _pose_stamped(store, stamp_ns, frame, pose7, big=False):
    t = store.types
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    x, y, z, qx, qy, qz, qw = (float(v) for v in pose7)
    msg = t["geometry_msgs/msg/PoseStamped"](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=nanosec), frame_id=frame),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))
    return bytes(store.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped",
                                     little_endian=not big))


def _truth_both_ways(messages, store, monkeypatch):
    """read_ground_truth as it runs, and with the batched decode switched off (the loop)."""
    from graph_slam_backend.bags.replay import replay_truth

    def run():
        try:
            return replay_truth.read_ground_truth(messages, store)
        except Exception as exc:
            return exc

    got = run()
    with monkeypatch.context() as m:
        m.setattr(replay_truth, "_pose_stamped", lambda _messages: None)
        expected = run()
    return got, expected


@pytest.mark.parametrize("fault", [None, "non_unit", "other_frame", "big_endian", "nan",
                                   "far"])
def test_ground_truth_decoded_at_once_equals_the_loop(fault, monkeypatch):
    from graph_slam_backend.bags.replay import replay_truth

    store = jazzy_typestore()
    rng = np.random.default_rng(7)
    poses = rng.normal(size=(300, 7))
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    poses[:, 3:] *= 1.0 + rng.uniform(-1e-3, 1e-3, (300, 1))  # normalized by the reader
    stamps = 1_700_000_000_000_000_000 + 50_000_000 * rng.permutation(300)  # out of order
    frames = ["map"] * 300
    big = [False] * 300
    if fault == "non_unit":
        poses[120, 3:] *= 1.5
    elif fault == "other_frame":
        frames[40] = "world"  # another length: the loop
    elif fault == "big_endian":
        big[7] = True
    elif fault == "nan":
        poses[3, 0] = np.nan
    elif fault == "far":
        poses[9, 1] = 1e12
    messages = [("geometry_msgs/msg/PoseStamped",
                 _pose_stamped(store, stamps[i], frames[i], poses[i], big[i]))
                for i in range(300)]
    batched = []
    original = replay_truth._pose_stamped
    monkeypatch.setattr(replay_truth, "_pose_stamped",
                        lambda m: batched.append(original(m)) or batched[-1])
    got, expected = _truth_both_ways(messages, store, monkeypatch)
    assert (batched[0] is not None) == (fault is None)
    if isinstance(expected, Exception):
        assert type(got) is type(expected) and str(got) == str(expected)
        return
    assert np.array_equal(got[0], expected[0]) and got[0].dtype == expected[0].dtype
    assert np.array_equal(got[1], expected[1]) and got[1].dtype == expected[1].dtype


@pytest.mark.parametrize("fault", [None, "garbled", "other_frame", "two_types"])
def test_stretch_slots_as_columns_equal_message_by_message(fault, monkeypatch):
    """stretch_slots: a stretch's odometry loaded as columns, or message by message, alike."""
    from graph_slam_backend.backend import Backend
    from graph_slam_backend.bags.replay import replay_inputs
    from graph_slam_backend.bags.replay.replay_inputs import IN_RUN, OdometryRun, stretch_slots
    from graph_slam_backend.params.config import BackendConfig

    types = RosbagsTypes(jazzy_typestore())
    store = types.typestore
    rng = np.random.default_rng(4)
    stretch = []
    for k in range(300):
        if k % 19 == 3:
            stretch.append(("loop_closure", PWC, k, _message(types, PWC, k, "12.5", None, rng)))
        elif k % 29 == 5:
            stretch.append(("ground_truth", PWC, k, b"\x00\x01\x00\x00garbage"))
        else:
            frame = "elsewhere" if fault == "other_frame" and k == 40 else "odom"
            kind = PWC if fault == "two_types" and k == 50 else ODOM
            stretch.append(("odometry", kind, k,
                            _message(types, kind, 10**12 + k * 10**8, frame, "base_link", rng)))
    if fault == "garbled":
        stretch[60] = ("odometry", ODOM, 60, b"\x00\x01\x00\x00short")
    inputs = {"odometry": "odometry", "loop_closure": "loop_closure"}
    prepare = Backend(BackendConfig(mode="3d")).prepare_odometry_batch
    columns = replay_inputs._odometry_columns(stretch, inputs, store)
    assert (columns is not None) == (fault in (None, "other_frame"))
    runs, slots = [], []
    for as_columns in (True, False):
        with monkeypatch.context() as m:
            if not as_columns:
                m.setattr(replay_inputs, "_odometry_columns", lambda *_: None)
            run = OdometryRun()
            slots.append(stretch_slots(stretch, inputs, store, True, run, prepare))
            runs.append(run)
    a, b = runs
    assert a.stamps == b.stamps and a.frames == b.frames and a.children == b.children
    assert a.log_times == b.log_times
    for name in ("stamps", "poses7", "covariances", "cleared", "poses", "blocks"):
        assert np.array_equal(getattr(a.batch, name), getattr(b.batch, name)), name
    for x, y in zip(*slots, strict=True):
        if x is None or isinstance(x, Exception):
            assert type(x) is type(y) and str(x) == str(y)
            continue
        assert x[1] == y[1]
        if x[0] is not IN_RUN:
            assert x[0][:3] == y[0][:3] and np.array_equal(x[0][3], y[0][3])
