"""Bag I/O (graph_slam_backend.bags.bag_io) and bag making
(graph_slam_backend.bags.simulated.make_bag).

Written bags must read back identically with rosbags, with mcap + mcap_ros2 and with
rclpy.serialization, and carry the metadata rosbag2 Jazzy needs.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from graph_slam_backend.bags.bag_io import (
    LATCHED_QOS,
    BagReader,
    BagWriter,
    decode_pose_with_covariance,
    encode_path,
    jazzy_typestore,
    make_qos,
)
from graph_slam_backend.bags.simulated.make_bag import (
    MakeBagConfig,
    bag_form,
    simulate_source,
    write_bag,
)
from graph_slam_backend.geometry import se2
from graph_slam_backend.graph.pose_graph import EdgeKind
from msg_adapters import (
    RosbagsTypes,
    make_odometry,
    make_path,
    make_pose_with_covariance_stamped,
    make_transform_stamped,
    parse_frame_id_stamp,
)

PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"
PATH = "nav_msgs/msg/Path"
TF = "geometry_msgs/msg/TransformStamped"


def _unit_quat(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.concatenate([rng.normal(size=(n, 3)) * 10, _unit_quat(rng, n)], 1)


@pytest.fixture(scope="module", params=[None, "zstd"], ids=["uncompressed", "zstd"])
def sample_bag(request, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A bag with pose-with-covariance, path and transform messages, and what was written.

    Written uncompressed and with zstd chunks (what replay's output bag uses): every reader
    below must read both alike.
    """
    rng = np.random.default_rng(3)
    types = RosbagsTypes(jazzy_typestore())
    path = tmp_path_factory.mktemp("bags") / "sample"
    poses = _poses(rng, 20)
    covs = rng.normal(size=(20, 36))
    stamps = 1_000_000_000_000 + np.arange(20, dtype=np.int64) * 50_000_000 + 7
    written = []
    with BagWriter(path, custom_data={"purpose": "test"}, compression=request.param) as writer:
        writer.add_topic("odometry", PWC)
        writer.add_topic("optimized_path", PATH, LATCHED_QOS)
        writer.add_topic("map_to_odom", TF, make_qos(reliability="best_effort", depth=5))
        for k in range(20):
            msg = make_pose_with_covariance_stamped(types, int(stamps[k]), "odom", poses[k],
                                                    covs[k])
            writer.write("odometry", int(stamps[k]), msg)
            written.append(("odometry", int(stamps[k]), msg))
            if k % 5 == 4:
                p = make_path(types, int(stamps[k]), "map", stamps[:k + 1], poses[:k + 1])
                writer.write("optimized_path", int(stamps[k]), p)
                written.append(("optimized_path", int(stamps[k]), p))
                t = make_transform_stamped(types, int(stamps[k]), "map", "odom", poses[k])
                writer.write("map_to_odom", int(stamps[k]), t)
                written.append(("map_to_odom", int(stamps[k]), t))
    return {"path": path, "written": written, "poses": poses, "covs": covs, "stamps": stamps,
            "compression": request.param}


def _pose7(p) -> list[float]:
    return [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
            p.orientation.z, p.orientation.w]


def _summary(topic: str, msg) -> tuple:
    """Comparable content of a message of either family (rosbags, rclpy or mcap_ros2)."""
    stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id)
    if topic == "odometry":
        return stamp + (tuple(_pose7(msg.pose.pose)), tuple(float(c) for c in
                                                          msg.pose.covariance))
    if topic == "optimized_path":
        return stamp + tuple(
            (p.header.stamp.sec, p.header.stamp.nanosec, p.header.frame_id,
             tuple(_pose7(p.pose))) for p in msg.poses)
    t = msg.transform
    return stamp + (msg.child_frame_id, t.translation.x, t.translation.y, t.translation.z,
                    t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w)


def test_rosbags_reads_back_identically(sample_bag):
    with BagReader(sample_bag["path"]) as bag:
        got = [(t, lt, _summary(t, m)) for t, lt, m in bag.decoded()]
        assert bag.topics["odometry"].count == 20
        assert bag.topics["optimized_path"].msgtype == PATH
    want = [(t, lt, _summary(t, m)) for t, lt, m in sample_bag["written"]]
    assert got == want


def test_mcap_ros2_reads_back_identically(sample_bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(sample_bag["path"] / "sample.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        got = [(channel.topic, message.log_time, _summary(channel.topic, decoded))
               for _, channel, message, decoded in reader.iter_decoded_messages()]
    want = [(t, lt, _summary(t, m)) for t, lt, m in sample_bag["written"]]
    assert got == want


def test_mcap_channels_carry_ros2_profile_and_qos(sample_bag):
    from mcap.reader import make_reader

    with open(sample_bag["path"] / "sample.mcap", "rb") as stream:
        reader = make_reader(stream)
        header = reader.get_header()
        summary = reader.get_summary()
    assert header.profile == "ros2"
    assert {c.compression for c in summary.chunk_indexes} == {sample_bag["compression"] or ""}
    channels = {c.topic: c for c in summary.channels.values()}
    assert {c.message_encoding for c in channels.values()} == {"cdr"}
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    latched = yaml.safe_load(channels["optimized_path"].metadata["offered_qos_profiles"])
    assert latched[0]["durability"] == "transient_local"


def test_rclpy_deserializes_the_raw_bytes(sample_bag):
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from nav_msgs.msg import Path as RclpyPath
    from rclpy.serialization import deserialize_message

    classes = {"odometry": PoseWithCovarianceStamped, "optimized_path": RclpyPath,
               "map_to_odom": TransformStamped}
    with BagReader(sample_bag["path"]) as bag:
        got = [(m.topic, m.log_time_ns,
                _summary(m.topic, deserialize_message(bytes(m.data), classes[m.topic])))
               for m in bag.messages()]
    want = [(t, lt, _summary(t, m)) for t, lt, m in sample_bag["written"]]
    assert got == want


def test_metadata_yaml_has_what_rosbag2_jazzy_reads(sample_bag):
    meta = yaml.safe_load((sample_bag["path"] / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["sample.mcap"]
    assert info["files"][0]["path"] == "sample.mcap"
    assert info["message_count"] == len(sample_bag["written"])
    assert info["compression_mode"] == "" and info["compression_format"] == ""
    assert info["custom_data"]["purpose"] == "test"
    assert isinstance(info["ros_distro"], str)
    assert info["duration"]["nanoseconds"] >= 0
    assert info["starting_time"]["nanoseconds_since_epoch"] == int(sample_bag["stamps"][0])
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics["odometry"]["message_count"] == 20
    for entry in topics.values():
        md = entry["topic_metadata"]
        assert md["serialization_format"] == "cdr"
        assert md["type_description_hash"].startswith("RIHS01_")
        qos = md["offered_qos_profiles"]
        assert isinstance(qos, list) and len(qos) == 1  # v9: a YAML sequence, string enums
        assert set(qos[0]) >= {"history", "depth", "reliability", "durability", "deadline",
                               "lifespan", "liveliness", "liveliness_lease_duration",
                               "avoid_ros_namespace_conventions"}
    assert topics["optimized_path"]["topic_metadata"]["offered_qos_profiles"][0] == {
        "history": "keep_last", "depth": 1, "reliability": "reliable",
        "durability": "transient_local",
        "deadline": {"sec": 9223372036, "nsec": 854775807},
        "lifespan": {"sec": 9223372036, "nsec": 854775807},
        "liveliness": "automatic",
        "liveliness_lease_duration": {"sec": 9223372036, "nsec": 854775807},
        "avoid_ros_namespace_conventions": False,
    }
    assert topics["odometry"]["topic_metadata"]["offered_qos_profiles"][0]["durability"] == \
        "volatile"
    best_effort = topics["map_to_odom"]["topic_metadata"]["offered_qos_profiles"][0]
    assert best_effort["reliability"] == "best_effort" and best_effort["depth"] == 5


def test_qos_is_read_back(sample_bag):
    with BagReader(sample_bag["path"]) as bag:
        qos = bag.topics["optimized_path"].qos
    assert qos[0].durability.name == "TRANSIENT_LOCAL" and qos[0].depth == 1


def test_bare_mcap_and_folder_without_metadata(sample_bag, tmp_path):
    mcap_file = sample_bag["path"] / "sample.mcap"
    with BagReader(mcap_file) as bag:
        bare = [(m.topic, m.log_time_ns, bytes(m.data)) for m in bag.messages(["odometry"])]
    folder = tmp_path / "only_mcap"
    folder.mkdir()
    (folder / "x.mcap").write_bytes(mcap_file.read_bytes())
    with BagReader(folder) as bag:
        loose = [(m.topic, m.log_time_ns, bytes(m.data)) for m in bag.messages(["odometry"])]
    with BagReader(sample_bag["path"]) as bag:
        full = [(m.topic, m.log_time_ns, bytes(m.data)) for m in bag.messages(["odometry"])]
    assert bare == loose == full and len(full) == 20


def test_recorded_order_with_ties_and_several_chunks(tmp_path):
    """Equal log times keep write order, also across MCAP chunks (> 1 MiB of data)."""
    types = RosbagsTypes(jazzy_typestore())
    order = []
    big = np.zeros((4000, 7))
    big[:, 6] = 1.0
    with BagWriter(tmp_path / "ties") as writer:
        writer.add_topic("a", PWC)
        writer.add_topic("b", PATH)
        for k in range(60):
            t = 1_000_000_000 + (k // 3) * 1000  # three messages per log time
            if k % 2:
                raw = encode_path(k, "map", np.arange(4000, dtype=np.int64), big)  # ~290 kB
                writer.write_raw("b", t, raw)
                order.append(("b", t, raw))
            else:
                msg = make_pose_with_covariance_stamped(types, k, "odom", big[0], np.eye(6))
                writer.write("a", t, msg)
                order.append(("a", t, bytes(types.serialize(msg))))
    assert (tmp_path / "ties" / "ties.mcap").stat().st_size > 5 * 2**20
    with BagReader(tmp_path / "ties") as bag:
        got = [(m.topic, m.log_time_ns, bytes(m.data)) for m in bag.messages()]
    assert got == order


def test_unknown_topics_are_ignored_and_reader_must_be_open(sample_bag):
    reader = BagReader(sample_bag["path"])
    with pytest.raises(RuntimeError):
        _ = reader.topics
    with reader:
        assert list(reader.messages(["nope"])) == []
        assert reader.count(["odometry", "nope"]) == 20


def test_writer_refuses_existing_folder(sample_bag):
    from rosbags.rosbag2 import WriterError

    with pytest.raises(WriterError):
        BagWriter(sample_bag["path"]).open()


def test_writer_aborts_when_the_with_block_raises(tmp_path):
    path = tmp_path / "aborted"
    with pytest.raises(KeyError), BagWriter(path) as writer:
        writer.add_topic("odometry", PWC)
        writer.write_raw("nope", 1, b"")
    assert not (path / "metadata.yaml").exists()
    writer.close()  # closing an aborted writer does nothing


def test_reader_registers_the_bag_own_types_in_a_private_store(tmp_path):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    msgtype = "custom_msgs/msg/Tag"
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("string name\nint32 value", msgtype))
    path = tmp_path / "custom"
    with BagWriter(path, typestore=store) as writer:
        writer.add_topic("tags", msgtype)
        writer.write("tags", 5, store.types[msgtype]("a", 7))
    shared = jazzy_typestore()
    with BagReader(path) as bag:
        assert bag.typestore is not shared and msgtype not in shared.types
        assert [(t, m.name, m.value) for t, _, m in bag.decoded()] == [("tags", "a", 7)]
        assert bag.open() is bag  # opening twice is harmless


# ------------------------------------------------------------------------------ codecs
@pytest.mark.parametrize("frame", ["", "o", "odom", "map_frame", "1712.250000000"])
def test_fast_decode_matches_rosbags(frame):
    rng = np.random.default_rng(len(frame))
    types = RosbagsTypes(jazzy_typestore())
    store = types.typestore
    for child in ("b", "base_link_x"):
        msgs = [
            (PWC, make_pose_with_covariance_stamped(types, 123_456_789_012, frame,
                                                    rng.normal(size=7), rng.normal(size=36))),
            ("nav_msgs/msg/Odometry", make_odometry(types, 5, frame, child, rng.normal(size=7),
                                                    rng.normal(size=36))),
        ]
        for msgtype, msg in msgs:
            raw = bytes(store.serialize_cdr(msg, msgtype))
            stamp, frame_id, child_id, pose7, cov = decode_pose_with_covariance(raw, msgtype)
            assert stamp == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert frame_id == frame
            assert child_id == (child if msgtype.startswith("nav") else None)
            assert np.array_equal(pose7, _pose7(msg.pose.pose))
            assert np.array_equal(cov, msg.pose.covariance)
            big = bytes(store.serialize_cdr(msg, msgtype, little_endian=False))
            slow = decode_pose_with_covariance(big, msgtype, store)  # falls back to rosbags
            assert slow[0] == stamp and np.array_equal(slow[3], pose7)
            assert np.array_equal(slow[4], cov)


@pytest.mark.parametrize("frame", ["", "m", "map", "abcdefg", "a_longer_frame_name"])
@pytest.mark.parametrize("n", [0, 1, 2, 7])
def test_encode_path_is_byte_identical_to_builders(frame, n):
    rng = np.random.default_rng(n)
    types = RosbagsTypes(jazzy_typestore())
    stamps = rng.integers(0, 2**40, size=n)
    poses = _poses(rng, n)
    expected = bytes(types.serialize(make_path(types, 987_654_321_000, frame, stamps, poses)))
    assert encode_path(987_654_321_000, frame, stamps, poses) == expected


# ------------------------------------------------------------------------------ make_bag
def test_bag_form_inverts_newer_to_older_edges():
    g, _ = simulate_source("manhattan", 40, seed=1)
    e = int(np.flatnonzero(g.edge_kind == EdgeKind.LOOP_CLOSURE)[0])
    i, j = int(g.edge_i[e]), int(g.edge_j[e])
    ii, jj, meas = g.edge_i.copy(), g.edge_j.copy(), g.measurements.copy()
    ii[e], jj[e] = j, i  # the same closure stored newer -> older
    meas[e] = se2.inverse(meas[e])
    flipped = type(g)(2)
    flipped.add_poses(g.poses.copy())
    flipped.add_edges(ii, jj, meas, g.information.copy(), g.edge_kind.copy())
    bf = bag_form(flipped)
    k = int(np.flatnonzero((bf.edge_i == i) & (bf.edge_j == j))[0])
    assert np.allclose(bf.measurements[k], g.measurements[e], atol=1e-12)
    odo = bf.edge_kind == EdgeKind.ODOMETRY
    assert odo.sum() == g.num_poses - 1
    assert (bf.edge_i[odo] + 1 == bf.edge_j[odo]).all() and (bf.edge_i < bf.edge_j).all()


def test_make_bag_layout(tmp_path):
    graph, truth = simulate_source("manhattan", 120, seed=2)
    cfg = MakeBagConfig(rate_hz=10, closure_delay_s=0.25, node_period_s=1.0, seed=4)
    res = write_bag(graph, tmp_path / "sim", cfg, truth)
    n, m = res.graph.num_poses, res.messages_per_node
    assert m == 10 and res.odometry_messages == (n - 1) * m + 1
    node_stamps = set(res.node_stamps_ns.tolist())
    with BagReader(res.path) as bag:
        topics = bag.topics
        assert bag.custom_data["mode"] == "2d" and bag.custom_data["messages_per_node"] == "10"
        assert topics["odometry"].count == res.odometry_messages
        assert topics["loop_closure"].count == res.closure_messages > 0
        assert topics["ground_truth"].count == n
        odo_stamps, closures = [], []
        for msg in bag.messages():
            stamp, frame, _, _, _ = decode_pose_with_covariance(msg.data, PWC) \
                if msg.msgtype == PWC else (None, None, None, None, None)
            if msg.topic == "odometry":
                assert frame == "odom" and msg.log_time_ns == stamp
                odo_stamps.append(stamp)
            elif msg.topic == "loop_closure":
                closures.append((parse_frame_id_stamp(frame), stamp, msg.log_time_ns))
                assert len(frame.split(".")[1]) == 9
    assert np.all(np.diff(odo_stamps) > 0)
    odo_set = set(odo_stamps)
    for t_i, t_j, log in closures:
        assert t_i < t_j and log == t_j + 250_000_000
        assert t_i in odo_set and t_j in odo_set  # exact odometry stamps...
        assert t_i not in node_stamps and t_j not in node_stamps  # ...but not node stamps


def test_make_bag_cli(tmp_path, shared_datasets):
    out = tmp_path / "intel"
    done = subprocess.run(
        [sys.executable, "-m", "graph_slam_backend.make_bag", "--from-g2o",
         str(shared_datasets / "intel.g2o"), "--rate", "20", "--duration", "600", "-o", str(out),
         "--write-params", str(tmp_path / "p.yaml"), "--write-graph", str(tmp_path / "g.g2o"),
         "--wrong-closure-fraction", "0.1"],
        capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1],
    )
    assert done.returncode == 0, done.stderr
    assert "1228 nodes" in done.stdout and "(26 wrong)" in done.stdout
    params = yaml.safe_load((tmp_path / "p.yaml").read_text())["/**"]["ros__parameters"]
    assert params["keyframe_time"] == pytest.approx(600 / 1227, abs=1e-9)
    assert (tmp_path / "g.g2o").is_file() and (out / "metadata.yaml").is_file()
    again = subprocess.run(
        [sys.executable, "-m", "graph_slam_backend.make_bag", "--simulate", "helix", "-o",
         str(out)], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert again.returncode == 2 and "exists" in again.stderr
