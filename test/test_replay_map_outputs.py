"""Replay's output bag as a map (absolute names, /tf, markers), its size, TUM files and PNG.

* The output bag: absolute topic names, ``/tf`` (map -> odom) and ``/graph_markers`` beside
  ``/optimized_path``, zstd chunks that rosbags, mcap_ros2 and rclpy all read.
* ``optimized_path`` / ``graph_markers``: after optimizations only, within the byte budget
  (``--path-on-keyframes`` and ``--path-budget inf`` give more).
* ``ground_truth.tum`` beside ``trajectory.tum``: evo's ``evo_ape tum ... -a`` and our own
  Umeyama alignment on the two files give summary.json's ATE.
* ``nav_msgs/Odometry`` odometry: ``child_frame_id`` checked against ``base_frame``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from simulated_bags import manhattan_bag

from graph_slam_backend.bags.bag_io import BagReader, BagWriter, jazzy_typestore
from graph_slam_backend.bags.replay.replay import ReplayOptions, replay
from graph_slam_backend.bags.replay.replay_files import plot_title
from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error
from msg_adapters import RosbagsTypes, make_odometry

ODOMETRY = "nav_msgs/msg/Odometry"


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    return manhattan_bag(tmp_path_factory.mktemp("map"), 150, seed=8, rate_hz=10.0)


@pytest.fixture(scope="module")
def replayed(made, tmp_path_factory):
    out = tmp_path_factory.mktemp("map_out") / "out"
    result = replay(made.path, made.backend_config(optimization_period=2.0),
                    options=ReplayOptions(out_dir=out, quiet=True))
    return out, result


def _graph_bytes(bag_dir) -> tuple[int, int, int]:
    """Bytes of /optimized_path + /graph_markers, the largest pair, and the number of pairs."""
    with BagReader(bag_dir) as bag:
        paths = [len(m.data) for m in bag.messages(["/optimized_path"])]
        markers = [len(m.data) for m in bag.messages(["/graph_markers"])]
    assert len(paths) == len(markers)
    pairs = [a + b for a, b in zip(paths, markers, strict=True)]
    return sum(pairs), max(pairs), len(pairs)


def test_output_bag_is_a_map_that_every_reader_opens(made, replayed):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import deserialize_message
    from visualization_msgs.msg import MarkerArray

    out, result = replayed
    s = result.summary
    bag_dir = out / "output_bag"
    with BagReader(bag_dir) as bag:
        topics = bag.topics
        assert all(name.startswith("/") for name in topics)
        assert topics["/tf"].msgtype == "tf2_msgs/msg/TFMessage"
        assert topics["/graph_markers"].msgtype == "visualization_msgs/msg/MarkerArray"
        assert topics["/graph_markers"].count == topics["/optimized_path"].count \
            == s["optimization"]["paths_recorded"]
        assert topics["/tf"].count == topics["/map_to_odom"].count
        tf = list(bag.decoded(["/tf"]))[-1][2]  # tf2_msgs via the rosbags type store
        markers_raw = [bytes(m.data) for m in bag.messages(["/graph_markers"])]
        last_tf = list(bag.decoded(["/map_to_odom"]))[-1][2]
    assert [(t.header.frame_id, t.child_frame_id) for t in tf.transforms] == [("map", "odom")]
    assert tf.transforms[0].transform.translation.x == last_tf.transform.translation.x
    markers = deserialize_message(markers_raw[-1], MarkerArray)  # rclpy reads them
    keyframes = [m for m in markers.markers if m.ns == "keyframes"][0]
    assert len(keyframes.points) == s["keyframes"]
    assert {m.header.frame_id for m in markers.markers} == {"map"}
    mcap_file = next(bag_dir.glob("*.mcap"))
    with open(mcap_file, "rb") as stream:  # zstd chunks, decoded by mcap_ros2 too
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert {c.compression for c in reader.get_summary().chunk_indexes} == {"zstd"}
        decoded = {channel.topic: msg for _, channel, _, msg in
                   reader.iter_decoded_messages(topics=["/tf", "/graph_markers"])}
    assert decoded["/tf"].transforms[0].child_frame_id == "odom"
    assert len(decoded["/graph_markers"].markers) == 4


def test_paths_after_optimizations_within_the_budget(made, replayed, tmp_path):
    out, result = replayed
    s = result.summary["optimization"]
    input_bytes = sum(f.stat().st_size for f in made.path.glob("*.mcap"))
    total, largest, count = _graph_bytes(out / "output_bag")
    assert count == s["paths_recorded"] < s["runs"]  # the budget held some back
    # each recording started within budget: at most one pair over it, plus the final one
    assert total <= input_bytes + 2 * largest
    final_stamps, final_poses = result.final_path
    assert np.array_equal(final_stamps, result.keyframe_stamps_ns)
    config = made.backend_config(optimization_period=2.0)
    every = replay(made.path, config, options=ReplayOptions(
        out_dir=tmp_path / "inf", path_budget=float("inf"), write_png=False, quiet=True))
    assert every.summary["optimization"]["paths_recorded"] == every.summary["optimization"][
        "runs"]
    node = replay(made.path, config, options=ReplayOptions(
        out_dir=tmp_path / "keyframes", path_on_keyframes=True, write_png=False, quiet=True,
        compression=None))
    opt = node.summary["optimization"]
    assert opt["paths_recorded"] == opt["paths_published"] > opt["runs"]
    node_total, _, _ = _graph_bytes(tmp_path / "keyframes" / "output_bag")
    assert node_total > 3 * input_bytes  # what the budget prevents
    sizes = {name: sum(f.stat().st_size for f in (d / "output_bag").glob("*.mcap"))
             for name, d in (("default", out), ("keyframes", tmp_path / "keyframes"))}
    print(f"input {input_bytes} B, output: default {sizes['default']} B, path on keyframes "
          f"uncompressed {sizes['keyframes']} B")
    assert sizes["default"] <= 3 * input_bytes


def _read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    rows = np.loadtxt(path, ndmin=2)
    return np.round(rows[:, 0] * 1e9).astype(np.int64), rows[:, 1:]


def test_ground_truth_tum_reproduces_the_ate(replayed):
    out, result = replayed
    ate = result.summary["accuracy"]["ate_rmse_m"]["optimized"]
    gt_stamps, gt7 = _read_tum(out / "ground_truth.tum")
    est_stamps, est7 = _read_tum(out / "trajectory.tum")
    assert gt_stamps.size == result.summary["accuracy"]["keyframes_matched"]
    keep = np.isin(est_stamps, gt_stamps)
    assert np.array_equal(est_stamps[keep], gt_stamps)
    # our own Umeyama alignment on the files' positions (x, y, z: the 3D form evo uses)
    ours = absolute_trajectory_error(est7[keep], gt7).rmse
    assert ours == pytest.approx(ate, rel=1e-6, abs=1e-9)
    # evo itself, as `evo_ape tum ground_truth.tum trajectory.tum -a` computes it
    script = (
        "import json, sys\n"
        "from evo.core import metrics, sync\n"
        "from evo.tools import file_interface\n"
        "ref = file_interface.read_tum_trajectory_file(sys.argv[1])\n"
        "est = file_interface.read_tum_trajectory_file(sys.argv[2])\n"
        "ref, est = sync.associate_trajectories(ref, est)\n"
        "est.align(ref, correct_scale=False)\n"
        "ape = metrics.APE(metrics.PoseRelation.translation_part)\n"
        "ape.process_data((ref, est))\n"
        "print(json.dumps(ape.get_statistic(metrics.StatisticsType.rmse)))\n"
    )
    done = subprocess.run([sys.executable, "-c", script, str(out / "ground_truth.tum"),
                           str(out / "trajectory.tum")], capture_output=True, text=True,
                          env={**os.environ, "HOME": str(out)}, timeout=120)
    assert done.returncode == 0, done.stderr
    evo_rmse = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"ATE RMSE: summary {ate:.9f} m, ours from the TUM files {ours:.9f} m, "
          f"evo {evo_rmse:.9f} m")
    assert evo_rmse == pytest.approx(ate, rel=1e-6, abs=1e-9)


def test_png_title_counts_and_ate(replayed):
    out, result = replayed
    s = result.summary
    title = plot_title(s["keyframes"], 7, 2, {**s, "closures": {"rejected": 5}})
    assert title.startswith(f"{s['keyframes']} keyframes, 7 loop closures in the graph, "
                            "2 rejected drawn (5 rejected in all")
    assert f"optimized {s['accuracy']['ate_rmse_m']['optimized']:.3f} m" in title
    plain = plot_title(10, 3, 0, {"closures": {"rejected": 0}, "accuracy": None})
    assert plain == "10 keyframes, 3 loop closures in the graph, 0 rejected drawn"
    assert (out / "trajectory.png").read_bytes()[:4] == b"\x89PNG"


def test_nav_msgs_odometry_child_frame_is_checked(tmp_path):
    types = RosbagsTypes(jazzy_typestore())
    cov = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4]).ravel()
    start = 3_000_000_000
    with BagWriter(tmp_path / "odom") as w:
        w.add_topic("odometry", ODOMETRY)
        for k in range(30):
            t = start + k * 100_000_000
            child = "camera" if k == 4 else "base_link"
            w.write("odometry", t, make_odometry(types, t, "odom", child,
                                                 [0.2 * k, 0, 0, 0, 0, 0, 1], cov))
    result = replay(tmp_path / "odom", options=ReplayOptions(out_dir=tmp_path / "out",
                                                              write_png=False))
    s = result.summary
    assert s["odometry"]["received"] == 30 and s["odometry"]["accepted"] == 29
    assert s["odometry"]["rejected_by_reason"] == {"bad_frame": 1}
    assert result.keyframe_stamps_ns.size >= 2
    slow = replay(tmp_path / "odom", options=ReplayOptions(fast_decode=False))
    assert slow.summary["counters"] == s["counters"]
    with BagReader(tmp_path / "odom") as src, BagReader(tmp_path / "out" / "output_bag") as out:
        assert out.topics["/odometry"].msgtype == ODOMETRY
        assert [bytes(m.data) for m in out.messages(["/odometry"])] == \
            [bytes(m.data) for m in src.messages(["odometry"])]
