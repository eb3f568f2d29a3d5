"""The struct CDR encoders of replay's per-message outputs give rosbags' bytes.

``corrected_pose`` (``PoseWithCovarianceStamped``), ``map_to_odom`` (``TransformStamped``) and
``/tf`` (``TFMessage``) are written by :mod:`msg_adapters.serialized`'s encoders:
byte-identical to ``serialize_cdr`` of the :mod:`msg_adapters` builders' messages for every
alignment of the frame names (lengths 0-10, non-ASCII), stamps before 1970 and near the
int32 limit, and refusing what the builders refuse.  A replay's output bag holds those bytes.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.bags.bag_io import BagReader, jazzy_typestore
from graph_slam_backend.bags.replay.replay import ReplayOptions, replay
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag
from msg_adapters import (
    RosbagsTypes,
    make_pose_with_covariance_stamped,
    make_tf_message,
    make_transform_stamped,
)
from msg_adapters.serialized import (
    encode_pose_with_covariance_stamped,
    encode_tf_message,
    encode_transform_stamped,
)

PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"
TFS = "geometry_msgs/msg/TransformStamped"
TFM = "tf2_msgs/msg/TFMessage"
STAMPS = [0, 5, 123_456_789_012, -1, -(2**31) * 10**9, (2**31 - 1) * 10**9 + 999_999_999]


@pytest.mark.parametrize("n", range(11))
def test_encoders_are_byte_identical_to_rosbags(n):
    rng = np.random.default_rng(n)
    types = RosbagsTypes(jazzy_typestore())
    store = types.typestore
    parent, child = "m" * n, "é" * (n % 3) + "b" * (10 - n)
    for stamp in STAMPS:
        pose, cov = rng.normal(size=7), rng.normal(size=(6, 6))
        assert encode_pose_with_covariance_stamped(stamp, parent, pose, cov) == \
            store.serialize_cdr(make_pose_with_covariance_stamped(types, stamp, parent, pose,
                                                                  cov), PWC)
        assert encode_pose_with_covariance_stamped(stamp, parent, pose, cov.ravel()) == \
            encode_pose_with_covariance_stamped(stamp, parent, pose, cov)
        t1 = make_transform_stamped(types, stamp, parent, child, pose)
        assert encode_transform_stamped(stamp, parent, child, pose) == store.serialize_cdr(t1, TFS)
        t2 = make_transform_stamped(types, 7, child, parent, -pose)
        for transforms, raw in (([], []), ([t1], [(stamp, parent, child, pose)]),
                                ([t1, t2], [(stamp, parent, child, pose),
                                            (7, child, parent, -pose)])):
            assert encode_tf_message(raw) == store.serialize_cdr(
                make_tf_message(types, transforms), TFM)


def test_encoders_refuse_what_the_builders_refuse():
    types = RosbagsTypes(jazzy_typestore())
    for bad in (dict(stamp=2**31 * 10**9), dict(stamp=1.5), dict(pose=np.zeros(6)),
                dict(cov=np.zeros(35))):
        args = {"stamp": 1, "pose": np.zeros(7), "cov": np.zeros(36), **bad}
        with pytest.raises((ValueError, TypeError)) as ours:
            encode_pose_with_covariance_stamped(args["stamp"], "map", args["pose"], args["cov"])
        with pytest.raises(type(ours.value)):
            make_pose_with_covariance_stamped(types, args["stamp"], "map", args["pose"],
                                              args["cov"])
    with pytest.raises(ValueError):
        encode_transform_stamped(1, "map", "odom", np.zeros((7, 1)))
    with pytest.raises(ValueError):
        encode_tf_message([(-(2**31) * 10**9 - 1, "map", "odom", np.zeros(7))])


def test_output_bag_holds_the_builders_bytes(tmp_path):
    graph, truth = simulate_source("manhattan", 30, seed=4)
    made = write_bag(graph, tmp_path / "bag", MakeBagConfig(rate_hz=10.0, seed=4), truth)
    config = made.backend_config(optimization_period=2.0)
    result = replay(made.path, config, options=ReplayOptions(
        out_dir=tmp_path / "out", quiet=True, write_png=False))
    types = RosbagsTypes(jazzy_typestore())
    store = types.typestore
    seen = {}
    with BagReader(tmp_path / "out" / "output_bag") as bag:
        for m in bag.messages(["/corrected_pose", "/map_to_odom", "/tf"]):
            msg = store.deserialize_cdr(m.data, m.msgtype)
            if m.topic == "/corrected_pose":
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                again = make_pose_with_covariance_stamped(
                    types, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                    msg.header.frame_id, [p.x, p.y, p.z, q.x, q.y, q.z, q.w],
                    msg.pose.covariance)
            else:
                again = msg  # rebuilt by rosbags from our bytes
            assert bytes(m.data) == store.serialize_cdr(again, m.msgtype)
            seen[m.topic] = seen.get(m.topic, 0) + 1
    assert seen["/corrected_pose"] > 0 and seen["/map_to_odom"] == seen["/tf"] > 0
    assert seen["/map_to_odom"] == result.summary["optimization"]["published"]
