"""Offline replay (graph_slam_backend.bags.replay.replay) of bags made by
graph_slam_backend.bags.simulated.make_bag.

Round trip: with parameters that make every graph node a keyframe and carry the graph's
information, replaying a bag rebuilds the graph the bag encodes, and the optimized poses
equal ``solver.optimize`` on that graph.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from graph_slam_backend.bags.bag_io import BagReader, BagWriter, jazzy_typestore
from graph_slam_backend.bags.replay.replay import (
    ReplayOptions,
    ReplayTopics,
    load_parameters,
    replay,
)
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag
from graph_slam_backend.geometry import pose_to_pose7
from graph_slam_backend.io.g2o import read_g2o
from graph_slam_backend.params.parameters_file import parameters_yaml
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2
from msg_adapters import RosbagsTypes, make_pose_with_covariance_stamped, path_to_arrays

REPO = Path(__file__).resolve().parents[1]


def pose_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Largest component difference of two pose arrays (angles wrapped, q ~ -q)."""
    if a.shape[1] == 3:
        d = a - b
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        return float(np.abs(d).max())
    quat = np.minimum(np.abs(a[:, 3:] - b[:, 3:]).max(1), np.abs(a[:, 3:] + b[:, 3:]).max(1))
    return float(max(np.abs(a[:, :3] - b[:, :3]).max(), quat.max()))


@pytest.fixture(scope="module")
def intel_bag(tmp_path_factory, shared_datasets):
    graph = read_g2o(shared_datasets / "intel.g2o")
    return write_bag(graph, tmp_path_factory.mktemp("intel") / "bag",
                     MakeBagConfig(rate_hz=10.0), source="intel")


@pytest.fixture(scope="module", params=["delta", "absolute"])
def helix_bag(request, tmp_path_factory):
    graph, truth = simulate_source("helix", 160, seed=3)
    return write_bag(graph, tmp_path_factory.mktemp(f"helix_{request.param}") / "bag",
                     MakeBagConfig(rate_hz=10.0, odometry_covariance=request.param), truth)


@pytest.fixture(scope="module")
def manhattan_bag(tmp_path_factory):
    graph, truth = simulate_source("manhattan", 200, seed=5)
    return write_bag(graph, tmp_path_factory.mktemp("manhattan") / "bag",
                     MakeBagConfig(rate_hz=10.0, wrong_closure_fraction=0.1,
                                   ground_truth_format="path", seed=5), truth)


def test_round_trip_intel(intel_bag):
    config = intel_bag.backend_config(optimization_period=400.0)
    result = replay(intel_bag.path, config)
    s = result.summary
    assert s["keyframes"] == intel_bag.graph.num_poses == 1228
    assert s["closures"]["accepted"] == 256 and s["closures"]["rejected"] == 0
    assert np.array_equal(result.keyframe_stamps_ns, intel_bag.node_stamps_ns)
    reference = optimize(intel_bag.graph, SolverConfig(max_iterations=200))
    assert reference.status == "converged"
    # intel has a soft mode: chi2 equal to 1e-12 relative leaves ~1e-5 rad along it, and
    # the warm-started ticks stop (relative_tolerance 1e-9) at another point of it
    assert pose_difference(result.optimized, reference.poses) < 5e-5
    assert s["final"]["chi2_final"] == pytest.approx(reference.chi2_final, rel=1e-9)


def test_round_trip_helix_3d(helix_bag):
    result = replay(helix_bag.path, helix_bag.backend_config(optimization_period=20.0))
    assert result.summary["keyframes"] == helix_bag.graph.num_poses
    assert result.summary["closures"]["accepted"] == helix_bag.closure_messages
    reference = optimize(helix_bag.graph, SolverConfig(max_iterations=200))
    assert pose_difference(result.optimized, reference.poses) < 1e-6
    ate = result.summary["accuracy"]["ate_rmse_m"]
    assert ate["optimized"] < 0.5 * ate["raw_odometry"]
    assert result.summary["accuracy"]["keyframes_matched"] == helix_bag.graph.num_poses


def test_outputs_and_summary(manhattan_bag, tmp_path):
    out = tmp_path / "out"
    result = replay(manhattan_bag.path, manhattan_bag.backend_config(optimization_period=10.0),
                    options=ReplayOptions(out_dir=out, quiet=True))
    s = json.loads((out / "summary.json").read_text())
    assert s["keyframes"] == manhattan_bag.graph.num_poses
    assert s["closures"]["accepted"] == manhattan_bag.closure_messages
    assert manhattan_bag.wrong_closures.size > 0
    assert s["messages_read"]["odometry"] == manhattan_bag.odometry_messages
    assert s["optimization"]["runs"] >= 2 and s["final"]["status"] == "converged"
    assert s["final"]["chi2_final"] > 0 and s["accuracy"]["keyframes_matched"] > 100
    assert set(s["accuracy"]["ate_rmse_m"]) == {"raw_odometry", "optimized"}
    # TUM trajectory: one line per keyframe, 8 columns, optimized poses
    rows = np.loadtxt(out / "trajectory.tum")
    assert rows.shape == (s["keyframes"], 8)
    assert np.allclose(rows[:, 1:], pose_to_pose7(result.optimized, 2), atol=1e-8)
    assert rows[0, 0] == pytest.approx(manhattan_bag.node_stamps_ns[0] / 1e9)
    assert (out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    written = read_g2o(out / "graph.g2o")
    assert written.num_edges == result.backend.graph.num_edges
    # the reported chi2 is what the written estimate scores on the written graph; the
    # solver's robust objective is beside it, never above it
    assert s["final"]["chi2_final"] == pytest.approx(chi2(written), rel=1e-12)
    assert s["final"]["objective_final"] <= s["final"]["chi2_final"] * (1 + 1e-12)
    # output bag: inputs copied byte for byte, outputs as the node publishes them
    with BagReader(manhattan_bag.path) as src:
        inputs = [(m.topic, m.log_time_ns, bytes(m.data)) for m in src.messages()]
    with BagReader(out / "output_bag") as bag:
        topics = bag.topics
        assert topics["/optimized_path"].qos[0].durability.name == "TRANSIENT_LOCAL"
        assert topics["/map_to_odom"].qos[0].durability.name == "TRANSIENT_LOCAL"
        # paths: after optimizations only (within the byte budget), the final one always
        assert topics["/optimized_path"].count == s["optimization"]["paths_recorded"]
        assert 1 <= s["optimization"]["paths_recorded"] <= s["optimization"]["runs"]
        assert s["optimization"]["paths_published"] > s["optimization"]["runs"]
        assert topics["/map_to_odom"].count == s["optimization"]["published"]
        # the node publishes on keyframes / odometry too, at most every 50 ms (bag time)
        published = s["optimization"]["published"]
        assert published - manhattan_bag.closure_messages <= topics["/corrected_pose"].count
        assert topics["/corrected_pose"].count <= published
        assert s["optimization"]["published"] > s["keyframes"]
        copied = [(m.topic.lstrip("/"), m.log_time_ns, bytes(m.data)) for m in bag.messages(
            ["/odometry", "/loop_closure", "/ground_truth"])]
        paths = list(bag.decoded(["/optimized_path"]))
        tf = list(bag.decoded(["/map_to_odom"]))[-1][2]
    assert copied == inputs
    stamps, poses7 = path_to_arrays(paths[-1][2])
    assert np.array_equal(stamps, result.keyframe_stamps_ns)
    assert np.allclose(poses7, pose_to_pose7(result.optimized, 2), atol=1e-12)
    assert paths[-1][2].header.frame_id == "map"
    assert tf.header.frame_id == "map" and tf.child_frame_id == "odom"
    with pytest.raises(FileExistsError):
        replay(manhattan_bag.path, options=ReplayOptions(out_dir=out))
    # replaying the output bag: its old outputs are replaced, not duplicated
    again = replay(out / "output_bag", manhattan_bag.backend_config(optimization_period=10.0),
                   options=ReplayOptions(out_dir=tmp_path / "again", write_png=False))
    assert np.array_equal(again.optimized, result.optimized)
    with BagReader(tmp_path / "again" / "output_bag") as bag:
        assert bag.topics["/optimized_path"].count == \
            again.summary["optimization"]["paths_recorded"]
        assert bag.topics["/tf"].count == again.summary["optimization"]["published"]
        assert bag.topics["/odometry"].count == manhattan_bag.odometry_messages


def test_deterministic_and_fast_decode_equals_rosbags(manhattan_bag):
    config = manhattan_bag.backend_config(optimization_period=5.0)
    a = replay(manhattan_bag.path, config)
    again = replay(manhattan_bag.path, config)
    assert np.array_equal(a.optimized, again.optimized)
    # rosbags + msg_adapters readers (which re-normalize quaternions): the same up to rounding
    b = replay(manhattan_bag.path, config, options=ReplayOptions(fast_decode=False))
    assert pose_difference(a.optimized, b.optimized) < 1e-9
    assert a.summary["counters"] == b.summary["counters"]


def test_timer_is_emulated_on_bag_time(manhattan_bag):
    config = manhattan_bag.backend_config(optimization_period=7.0)
    result = replay(manhattan_bag.path, config, options=ReplayOptions(final_optimization=False))
    with BagReader(manhattan_bag.path) as bag:
        logs = [m.log_time_ns for m in bag.messages(["odometry", "loop_closure",
                                                     "ground_truth"])]
    expected_ticks = (max(logs) - min(logs)) // 7_000_000_000
    opt = result.summary["optimization"]
    assert opt["timer_ticks"] == expected_ticks
    assert 0 < opt["runs"] <= expected_ticks


def test_default_parameters_file_and_rejections(tmp_path):
    """config/backend.yaml loads; closures/odometry the back-end refuses are counted by reason."""
    config, topics = load_parameters(REPO / "config" / "backend.yaml")
    assert topics.odometry == "odometry" and topics.loop_closure == "loop_closure"
    types = RosbagsTypes(jazzy_typestore())
    pwc = "geometry_msgs/msg/PoseWithCovarianceStamped"
    cov = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4]).ravel()
    start = 5_000_000_000
    with BagWriter(tmp_path / "bad") as w:
        w.add_topic("odometry", pwc)
        w.add_topic("loop_closure", pwc)
        for k in range(40):
            t = start + k * 100_000_000
            frame = "wrong_frame" if k == 7 else "odom"
            w.write("odometry", t, make_pose_with_covariance_stamped(
                types, t, frame, [0.1 * k, 0, 0, 0, 0, 0, 1], cov))
        end = start + 39 * 100_000_000
        closures = [("not-a-stamp", end), (f"{end // 10**9}.{end % 10**9:09d}", start),
                    ("5.000000000", end)]
        for frame, stamp_j in closures:
            w.write("loop_closure", end + 1, make_pose_with_covariance_stamped(
                types, stamp_j, frame, [3.9, 0, 0, 0, 0, 0, 1], cov))
    result = replay(tmp_path / "bad", config)
    s = result.summary
    assert s["odometry"]["rejected_by_reason"] == {"bad_frame": 1}
    assert s["closures"]["received"] == 3
    assert s["closures"]["accepted"] == 1
    assert s["closures"]["rejected_by_reason"] == {"bad_frame_id_stamp": 1, "stamp_order": 1}


def test_cli_with_topic_parameters(tmp_path):
    graph, truth = simulate_source("manhattan", 80, seed=1)
    made = write_bag(graph, tmp_path / "bag", MakeBagConfig(
        rate_hz=5.0, odometry_topic="/robot/odom_pose", loop_closure_topic="loops",
        ground_truth_topic="gt"), truth)
    params = yaml.safe_load(parameters_yaml(made.backend_config()))
    params["/**"]["ros__parameters"].update(
        {"odometry_topic": "/robot/odom_pose", "loop_closure_topic": "loops",
         "ground_truth_topic": "gt"})
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    config, topics = load_parameters(params_file)
    assert topics == ReplayTopics(odometry="/robot/odom_pose", loop_closure="loops",
                                  ground_truth="gt")
    out = tmp_path / "out"
    mcap_file = next((tmp_path / "bag").glob("*.mcap"))  # a bare .mcap works too
    done = subprocess.run(
        [sys.executable, "-m", "graph_slam_backend.replay", str(mcap_file), "--params",
         str(params_file), "--out", str(out), "--quiet"],
        capture_output=True, text=True, cwd=REPO,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""
    s = json.loads((out / "summary.json").read_text())
    assert s["keyframes"] == 80 and s["closures"]["accepted"] == made.closure_messages
    assert s["accuracy"]["ate_rmse_m"]["optimized"] < s["accuracy"]["ate_rmse_m"]["raw_odometry"]
    bad = subprocess.run([sys.executable, "-m", "graph_slam_backend.replay",
                          str(tmp_path / "missing")], capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2 and "error" in bad.stderr


def test_demo_runs(tmp_path, capsys):
    from graph_slam_backend.tools.demo import main as demo_main

    assert demo_main(["--duration", "80", "--out", str(tmp_path / "demo")]) == 0
    text = capsys.readouterr().out
    assert "keyframes:" in text and "ATE RMSE:" in text
    summary = json.loads((tmp_path / "demo" / "replay" / "summary.json").read_text())
    ate = summary["accuracy"]["ate_rmse_m"]
    assert ate["optimized"] < ate["raw_odometry"]
    assert (tmp_path / "demo" / "replay" / "trajectory.png").is_file()
