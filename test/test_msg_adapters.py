"""Tests of msg_adapters on real rclpy messages and on rosbags messages."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

if "HOME" not in os.environ and "ROS_LOG_DIR" not in os.environ:  # rcl needs one of them
    os.environ["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="ros_log_")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

import msg_adapters as ma  # noqa: E402
from msg_adapters import (  # noqa: E402
    InvalidPoseError,
    PoseLimits,
    RclpyTypes,
    RosbagsTypes,
)

RCLPY = RclpyTypes()
ROSBAGS = RosbagsTypes()
FAMILIES = [pytest.param(RCLPY, id="rclpy"), pytest.param(ROSBAGS, id="rosbags")]
RNG = np.random.default_rng(7)


def random_poses(n: int, rng: np.random.Generator = RNG) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.uniform(-50, 50, size=(n, 3)), q], axis=1)


def random_cov(rng: np.random.Generator = RNG) -> np.ndarray:
    a = rng.normal(size=(6, 6)) * 0.1
    return a @ a.T


# --------------------------------------------------------------------------- #
# Generic field-by-field comparison across the two families
# --------------------------------------------------------------------------- #
def field_names(msg: object) -> list[str] | None:
    if hasattr(msg, "get_fields_and_field_types"):
        return list(msg.get_fields_and_field_types())
    if dataclasses.is_dataclass(msg) and not isinstance(msg, type):
        # rosbags dataclasses list constants as fields too; use the type definition.
        return [name for name, _ in ROSBAGS.typestore.fielddefs[ma.msgtype_of(msg)][1]]
    return None


def assert_same(a: object, b: object, path: str = "msg") -> None:
    """Recursively compare two messages of any families, field by field."""
    fa, fb = field_names(a), field_names(b)
    if fa is not None or fb is not None:
        assert fa == fb, f"{path}: fields differ {fa} != {fb}"
        for name in fa:
            assert_same(getattr(a, name), getattr(b, name), f"{path}.{name}")
        return
    if isinstance(a, (str, bool, int, float)) and isinstance(b, (str, bool, int, float)):
        assert type(a) is type(b) or not isinstance(a, str), f"{path}: {a!r} vs {b!r}"
        assert a == b, f"{path}: {a!r} != {b!r}"
        return
    la, lb = list(a), list(b)  # lists, tuples, numpy arrays, array.array
    assert len(la) == len(lb), f"{path}: lengths {len(la)} != {len(lb)}"
    if la and field_names(la[0]) is not None:
        for k, (x, y) in enumerate(zip(la, lb, strict=True)):
            assert_same(x, y, f"{path}[{k}]")
    else:
        np.testing.assert_array_equal(np.asarray(la), np.asarray(lb), err_msg=path)


def rosbags_to_rclpy(msg: object) -> object:
    raw = ROSBAGS.serialize(msg)
    return deserialize_message(raw, RCLPY.get(ma.msgtype_of(msg)))


# --------------------------------------------------------------------------- #
# Message types namespace
# --------------------------------------------------------------------------- #
def test_import_does_not_load_ros():
    code = (
        "import sys, msg_adapters;"
        "bad=[m for m in sys.modules if m.split('.')[0] in "
        "('rclpy','rosbags','geometry_msgs','nav_msgs','std_msgs')];"
        "assert not bad, bad"
    )
    subprocess.run(
        [sys.executable, "-c", code], check=True, cwd=os.path.dirname(os.path.dirname(__file__))
    )


def test_msgtype_of_both_families():
    assert ma.msgtype_of(RCLPY.Pose()) == "geometry_msgs/msg/Pose"
    assert ma.msgtype_of(ROSBAGS.new("Pose")) == "geometry_msgs/msg/Pose"
    assert (
        ma.msgtype_of(RCLPY.PoseWithCovarianceStamped)
        == "geometry_msgs/msg/PoseWithCovarianceStamped"
    )
    assert RCLPY.get("nav_msgs/msg/Path") is RCLPY.Path


@pytest.mark.parametrize("short", [n for n in ma.SHORT_NAMES if n != "TFMessage"])
def test_rosbags_defaults_match_rclpy_defaults(short):
    default_bags = ROSBAGS.new(short)
    assert_same(default_bags, RCLPY.new(short), short)
    assert_same(rosbags_to_rclpy(default_bags), RCLPY.new(short), short)


def test_quaternion_default_is_identity():
    assert ROSBAGS.new("Quaternion").w == 1.0
    assert ROSBAGS.new("Pose").orientation.w == 1.0


def test_unknown_names():
    with pytest.raises(KeyError):
        ROSBAGS.get("NoSuchThing")
    with pytest.raises(KeyError):
        ROSBAGS.get("no_pkg/msg/Nothing")
    with pytest.raises(AttributeError):
        _ = RCLPY.NoSuchThing


# --------------------------------------------------------------------------- #
# Stamps
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("types", FAMILIES)
@pytest.mark.parametrize(
    "ns", [0, 1, 999_999_999, 1_000_000_000, 1712_250_000_000, 2**31 * 10**9 - 1, -1]
)
def test_stamp_round_trip(types, ns):
    stamp = ma.ns_to_stamp(ns, types.Time)
    assert 0 <= stamp.nanosec < 10**9
    assert ma.stamp_to_ns(stamp) == ns


def test_stamp_values_and_errors():
    stamp = ma.ns_to_stamp(-1, RCLPY.Time)
    assert (stamp.sec, stamp.nanosec) == (-1, 999_999_999)
    with pytest.raises(ValueError):
        ma.ns_to_stamp(2**31 * 10**9, RCLPY.Time)
    with pytest.raises(TypeError):
        ma.ns_to_stamp(1.5, RCLPY.Time)
    with pytest.raises(TypeError):
        ma.ns_to_stamp(True, RCLPY.Time)
    assert ma.stamp_to_ns(ma.ns_to_stamp(np.int64(5), ROSBAGS.Time)) == 5
    with pytest.raises(ValueError):
        ma.stamp_to_ns(ROSBAGS.Time(sec=0, nanosec=1_000_000_000))


@pytest.mark.parametrize(
    ("text", "ns"),
    [
        ("1712.250000000", 1712_250_000_000),
        ("0.000000001", 1),
        ("1712.25", 1712_250_000_000),
        ("1712", 1712_000_000_000),
        ("0.5", 500_000_000),
        ("1712.123456789", 1712_123_456_789),
        ("4294967296.999999999", 4294967296_999_999_999),
        ("0001.1", 1_100_000_000),
    ],
)
def test_parse_frame_id_stamp_exact(text, ns):
    value = ma.parse_frame_id_stamp(text)
    assert isinstance(value, int) and value == ns


@pytest.mark.parametrize(
    "text",
    [
        "",
        "abc",
        "1.2.3",
        "-1.0",
        "1e3",
        "inf",
        "nan",
        "1712.",
        ".5",
        " 1712.25",
        "1712.25 ",
        "+1.0",
        "1712.1234567890",
        "1_000.0",
        "\u0661\u0662.5",
        "0x10",
        "1712,25",
    ],
)
def test_parse_frame_id_stamp_rejects(text):
    with pytest.raises(ValueError) as err:
        ma.parse_frame_id_stamp(text)
    assert repr(text) in str(err.value)


def test_parse_frame_id_stamp_rejects_non_str():
    with pytest.raises(ValueError):
        ma.parse_frame_id_stamp(1712.25)  # type: ignore[arg-type]


def test_format_frame_id_stamp():
    assert ma.format_frame_id_stamp(1712_250_000_000) == "1712.250000000"
    assert ma.format_frame_id_stamp(1) == "0.000000001"
    for ns in RNG.integers(0, 2**62, size=200).tolist():
        assert ma.parse_frame_id_stamp(ma.format_frame_id_stamp(ns)) == ns
    with pytest.raises(ValueError):
        ma.format_frame_id_stamp(-1)


# --------------------------------------------------------------------------- #
# Poses
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("types", FAMILIES)
def test_pose_round_trip(types):
    for pose7 in random_poses(20):
        msg = ma.array_to_pose(pose7, types)
        np.testing.assert_allclose(ma.pose_to_array(msg), pose7, rtol=0, atol=1e-15)
        tf = ma.array_to_transform(pose7, types)
        np.testing.assert_allclose(ma.transform_to_array(tf), pose7, rtol=0, atol=1e-15)


def make_pose(types, x=1.0, y=2.0, z=3.0, q=(0.0, 0.0, 0.0, 1.0)):
    return types.Pose(
        position=types.Point(x=x, y=y, z=z),
        orientation=types.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
    )


@pytest.mark.parametrize("types", FAMILIES)
@pytest.mark.parametrize(
    ("q", "reason"),
    [
        ((np.nan, 0.0, 0.0, 1.0), "non_finite"),
        ((0.0, 0.0, np.inf, 1.0), "non_finite"),
        ((0.0, 0.0, 0.0, 0.0), "zero_quaternion"),
        ((1e-310, 0.0, 0.0, 1e-310), "zero_quaternion"),
        ((0.0, 0.0, 0.0, 1.5), "non_unit_quaternion"),
        ((0.0, 0.0, 0.0, 0.5), "non_unit_quaternion"),
        ((1e-200, 0.0, 0.0, 0.0), "non_unit_quaternion"),
        ((1e200, 0.0, 0.0, 1e200), "non_unit_quaternion"),
    ],
)
def test_quaternion_rejections(types, q, reason):
    with pytest.raises(InvalidPoseError) as err:
        ma.pose_to_array(make_pose(types, q=q), field="msg.pose.pose")
    assert err.value.reason == reason
    assert "msg.pose.pose" in str(err.value)
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("types", FAMILIES)
def test_near_unit_quaternion_is_normalized_and_sign_kept(types):
    q = np.array([0.1, -0.2, 0.3, -0.9])
    q *= 1.005 / np.linalg.norm(q)
    out = ma.pose_to_array(make_pose(types, q=tuple(q)))
    assert np.linalg.norm(out[3:]) == pytest.approx(1.0, abs=1e-15)
    assert out[6] < 0.0
    np.testing.assert_allclose(out[3:], q / 1.005)


@pytest.mark.parametrize("types", FAMILIES)
def test_translation_limits(types):
    with pytest.raises(InvalidPoseError) as err:
        ma.pose_to_array(make_pose(types, x=2e6))
    assert err.value.reason == "translation_too_large"
    with pytest.raises(InvalidPoseError) as err:
        ma.pose_to_array(make_pose(types, y=np.nan))
    assert err.value.reason == "non_finite"
    out = ma.pose_to_array(make_pose(types, x=2e6), PoseLimits(max_translation=1e7))
    assert out[0] == 2e6


def test_validate_pose7_batch_reports_index():
    poses = random_poses(5)
    poses[3, 3:] *= 2.0
    with pytest.raises(InvalidPoseError) as err:
        ma.validate_pose7(poses, field="path.poses")
    assert err.value.index == 3 and "path.poses[3]" in str(err.value)
    assert ma.validate_pose7(np.empty((0, 7))).shape == (0, 7)
    with pytest.raises(InvalidPoseError) as err:
        ma.validate_pose7(np.zeros(6))
    assert err.value.reason == "bad_shape"


def test_pose_limits_validation():
    with pytest.raises(ValueError):
        PoseLimits(quaternion_tolerance=0.0)
    with pytest.raises(ValueError):
        PoseLimits(max_translation=-1.0)


def test_yaw_helpers():
    yaw = np.linspace(-np.pi, np.pi, 41)
    q = ma.quaternion_from_yaw(yaw)
    assert q.shape == (41, 4)
    back = ma.yaw_from_quaternion(q)
    np.testing.assert_allclose(np.cos(back - yaw), 1.0, atol=1e-12)
    assert np.all(back >= -np.pi) and np.all(back < np.pi)
    assert ma.yaw_from_quaternion(ma.quaternion_from_yaw(np.pi)) == pytest.approx(-np.pi)
    # -q is the same rotation
    np.testing.assert_allclose(ma.yaw_from_quaternion(-q[1:-1]), back[1:-1], atol=1e-12)
    p2 = np.array([[1.0, 2.0, 0.3], [-4.0, 5.0, -2.9]])
    p7 = ma.pose2d_to_pose7(p2)
    np.testing.assert_allclose(ma.pose7_to_pose2d(p7), p2, atol=1e-12)
    assert ma.wrap_angle(3 * np.pi) == pytest.approx(-np.pi)


# --------------------------------------------------------------------------- #
# Covariance fields
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("types", FAMILIES)
def test_covariance_round_trip(types):
    cov = np.arange(36.0).reshape(6, 6)  # row-major check: element [0, 1] is index 1
    flat = ma.covariance_to_msg(cov)
    assert isinstance(flat, list) and len(flat) == 36 and all(type(v) is float for v in flat)
    assert flat[1] == 1.0 and flat[6] == 6.0
    msg = types.PoseWithCovariance(
        pose=types.Pose(
            position=types.Point(x=0.0, y=0.0, z=0.0),
            orientation=types.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        ),
        covariance=ma.covariance_to_msg_array(cov),
    )
    back = ma.covariance_from_msg(msg.covariance)
    np.testing.assert_array_equal(back, cov)
    back[0, 0] = -1.0
    assert msg.covariance[0] == 0.0  # a copy, not a view
    with pytest.raises(ValueError):
        ma.covariance_from_msg([0.0] * 35)


# --------------------------------------------------------------------------- #
# Builders and readers
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("types", FAMILIES)
def test_pose_with_covariance_stamped_round_trip(types):
    pose7, cov = random_poses(1)[0], random_cov()
    msg = ma.make_pose_with_covariance_stamped(types, 1712_250_000_001, "map", pose7, cov)
    stamp, frame, p, c = ma.pose_with_covariance_to_arrays(msg)
    assert (stamp, frame) == (1712_250_000_001, "map")
    np.testing.assert_allclose(p, pose7, atol=1e-15)
    np.testing.assert_array_equal(c, cov)


@pytest.mark.parametrize("types", FAMILIES)
def test_odometry_round_trip(types):
    pose7, cov = random_poses(1)[0], random_cov()
    msg = ma.make_odometry(types, 42, "odom", "base_link", pose7, cov)
    stamp, frame, child, p, c = ma.odometry_to_arrays(msg)
    assert (stamp, frame, child) == (42, "odom", "base_link")
    np.testing.assert_allclose(p, pose7, atol=1e-15)
    np.testing.assert_array_equal(c, cov)


@pytest.mark.parametrize("types", FAMILIES)
def test_path_round_trip(types):
    n = 50
    stamps = 1712_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_007
    poses = random_poses(n)
    msg = ma.make_path(types, 99, "map", stamps, poses)
    assert ma.stamp_to_ns(msg.header.stamp) == 99 and msg.header.frame_id == "map"
    assert all(ps.header.frame_id == "map" for ps in msg.poses)
    s, p = ma.path_to_arrays(msg)
    assert s.dtype == np.int64
    np.testing.assert_array_equal(s, stamps)
    np.testing.assert_allclose(p, poses, atol=1e-15)


@pytest.mark.parametrize("types", FAMILIES)
def test_path_edge_cases(types):
    empty = ma.make_path(types, 0, "map", np.empty(0, dtype=np.int64), np.empty((0, 7)))
    assert len(empty.poses) == 0
    s, p = ma.path_to_arrays(empty)
    assert s.shape == (0,) and p.shape == (0, 7)
    with pytest.raises(ValueError):
        ma.make_path(types, 0, "map", [1, 2], np.zeros((3, 7)))
    with pytest.raises(TypeError):
        ma.make_path(types, 0, "map", [1.5], random_poses(1))


@pytest.mark.parametrize("types", FAMILIES)
def test_transform_stamped(types):
    pose7 = random_poses(1)[0]
    msg = ma.make_transform_stamped(types, 5, "map", "odom", pose7)
    assert msg.header.frame_id == "map" and msg.child_frame_id == "odom"
    np.testing.assert_allclose(ma.transform_to_array(msg.transform), pose7, atol=1e-15)


@pytest.mark.parametrize("types", FAMILIES)
def test_clock(types):
    msg = ma.make_clock(types, 1712_250_000_000)
    assert ma.stamp_to_ns(msg.clock) == 1712_250_000_000


def marker_inputs():
    kf = RNG.normal(size=(6, 3))
    odo = np.stack([kf[:-1], kf[1:]], axis=1)
    loops = np.stack([kf[[0]], kf[[5]]], axis=1)
    rejected = np.empty((0, 2, 3))
    return kf, odo, loops, rejected


@pytest.mark.parametrize("types", FAMILIES)
def test_marker_array(types):
    kf, odo, loops, rejected = marker_inputs()
    msg = ma.make_marker_array(types, 7, "map", kf, odo, loops, rejected)
    markers = msg.markers
    assert len(markers) == 4
    assert len({(m.ns, m.id) for m in markers}) == 4
    assert len({m.ns for m in markers}) == 4
    assert len({(m.color.r, m.color.g, m.color.b) for m in markers}) == 4
    kfm, odom, loopm, rejm = markers
    assert kfm.type == types.Marker.SPHERE_LIST
    assert {odom.type, loopm.type, rejm.type} == {types.Marker.LINE_LIST}
    assert kfm.action == odom.action == loopm.action == types.Marker.ADD
    assert rejm.action == types.Marker.DELETE and len(rejm.points) == 0
    assert len(kfm.points) == 6 and len(odom.points) == 10 and len(loopm.points) == 2
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in odom.points], odo.reshape(-1, 3))
    for m in markers:
        assert m.header.frame_id == "map" and ma.stamp_to_ns(m.header.stamp) == 7
        assert m.pose.orientation.w == 1.0 and m.color.a > 0 and m.scale.x > 0


def test_marker_array_shape_errors():
    with pytest.raises(ValueError):
        ma.make_marker_array(ROSBAGS, 0, "map", np.zeros((3, 2)), [], [], [])
    with pytest.raises(ValueError):
        ma.make_marker_array(ROSBAGS, 0, "map", [], np.zeros((3, 3)), [], [])


# --------------------------------------------------------------------------- #
# Serialization: rclpy <-> rclpy, rosbags -> rclpy, rclpy -> rosbags
# --------------------------------------------------------------------------- #
def built_messages(types):
    pose7, cov = random_poses(1, np.random.default_rng(3))[0], random_cov(np.random.default_rng(4))
    rng = np.random.default_rng(5)
    kf = rng.normal(size=(4, 3))
    odo = np.stack([kf[:-1], kf[1:]], axis=1)
    loops = np.stack([kf[[0]], kf[[3]]], axis=1)
    rejected = np.stack([kf[[1]], kf[[3]]], axis=1)
    stamps = np.array([10, 2_000_000_001, 3_999_999_999], dtype=np.int64)
    return {
        "pwcs": ma.make_pose_with_covariance_stamped(types, 1712_250_000_000, "map", pose7, cov),
        "path": ma.make_path(types, 11, "map", stamps, random_poses(3, np.random.default_rng(6))),
        "tf": ma.make_transform_stamped(types, 12, "map", "odom", pose7),
        "markers": ma.make_marker_array(types, 13, "map", kf, odo, loops, rejected),
        "clock": ma.make_clock(types, 14),
        "odom": ma.make_odometry(types, 15, "odom", "base_link", pose7, cov),
    }


MESSAGE_KEYS = ["pwcs", "path", "tf", "markers", "clock", "odom"]


@pytest.mark.parametrize("key", MESSAGE_KEYS)
def test_rclpy_serialize_round_trip(key):
    msg = built_messages(RCLPY)[key]
    raw = serialize_message(msg)
    back = deserialize_message(raw, type(msg))
    assert back == msg
    assert RCLPY.deserialize(RCLPY.serialize(msg), ma.msgtype_of(msg)) == msg


@pytest.mark.parametrize("key", MESSAGE_KEYS)
def test_rosbags_cdr_deserializes_in_rclpy(key):
    bags_msg = built_messages(ROSBAGS)[key]
    rclpy_msg = built_messages(RCLPY)[key]
    raw = ROSBAGS.typestore.serialize_cdr(bags_msg, ma.msgtype_of(bags_msg))
    decoded = deserialize_message(bytes(raw), type(rclpy_msg))
    assert decoded == rclpy_msg
    assert_same(decoded, bags_msg, key)
    assert_same(bags_msg, rclpy_msg, key)
    # Byte equality is not expected: alignment padding is left unspecified by CDR.


@pytest.mark.parametrize("key", MESSAGE_KEYS)
def test_rclpy_cdr_deserializes_in_rosbags(key):
    rclpy_msg = built_messages(RCLPY)[key]
    decoded = ROSBAGS.deserialize(serialize_message(rclpy_msg), ma.msgtype_of(rclpy_msg))
    assert_same(decoded, rclpy_msg, key)
    assert_same(decoded, built_messages(ROSBAGS)[key], key)


def test_readers_accept_deserialized_messages():
    rclpy_msg = built_messages(RCLPY)["path"]
    decoded = ROSBAGS.deserialize(serialize_message(rclpy_msg), "nav_msgs/msg/Path")
    s1, p1 = ma.path_to_arrays(decoded)
    s2, p2 = ma.path_to_arrays(rclpy_msg)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(p1, p2)


def test_tf_message_rosbags():
    tf = ma.make_transform_stamped(ROSBAGS, 1, "map", "odom", random_poses(1)[0])
    msg = ma.make_tf_message(ROSBAGS, [tf])
    back = ROSBAGS.deserialize(ROSBAGS.serialize(msg), "tf2_msgs/msg/TFMessage")
    assert_same(back, msg)
