"""Replay reads the node's parameters file as the node does (``ros2 param dump`` style too).

Node-name sections (``/graph_slam_backend``, namespaced, nested), wildcards (``/**``,
``/**/name``), ROS-level keys (``use_sim_time``, nested ``qos_overrides``) accepted and named
once in the log, ``--node-name`` choosing the entry.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from graph_slam_backend.bags.replay.replay_params import load_parameters, node_parameters
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag
from graph_slam_backend.params.config import ConfigError

REPO = Path(__file__).resolve().parents[1]

#: What ``ros2 param dump /graph_slam_backend`` writes (abridged), after a wildcard
#: section, and another node.
DUMP = {
    "/**": {"ros__parameters": {"optimization_period": 7.0, "map_frame": "world"}},
    "/graph_slam_backend": {"ros__parameters": {
        "optimization_period": 2.5,
        "odometry_topic": "/robot/odom",
        "use_sim_time": True,
        "start_type_description_service": True,
        "qos_overrides": {"/parameter_events": {"publisher": {
            "depth": 1000, "durability": "volatile", "history": "keep_last",
            "reliability": "reliable"}}},
    }},
    "/other_node": {"ros__parameters": {"optimization_period": 99.0}},
}


def _write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_param_dump_file_resolves_as_the_node(tmp_path, caplog):
    path = _write(tmp_path, DUMP)
    with caplog.at_level(logging.WARNING, logger="graph_slam_backend.bags.replay"):
        config, topics = load_parameters(path)  # default node: /graph_slam_backend
    assert config.optimization_period == 2.5  # its own entry comes after the wildcard
    assert config.map_frame == "world"  # the wildcard applies too
    assert topics.odometry == "/robot/odom"
    notes = [r.getMessage() for r in caplog.records]
    assert len(notes) == 1
    assert "qos_overrides" in notes[0] and "use_sim_time" in notes[0]
    other, _ = load_parameters(path, "other_node")
    assert other.optimization_period == 99.0 and other.map_frame == "world"
    nobody, _ = load_parameters(path, "somebody_else")
    assert nobody.optimization_period == 7.0
    # sections apply in the order of the file: a wildcard written last wins, as in rcl
    last = _write(tmp_path, {k: DUMP[k] for k in ("/graph_slam_backend", "/**")})
    assert load_parameters(last)[0].optimization_period == 7.0


def test_namespaces_wildcards_and_errors():
    nested = {"robot": {"graph_slam_backend": {"ros__parameters": {"optimization_period": 3.0}}},
              "/**/graph_slam_backend": {"ros__parameters": {"max_iterations": 5}}}
    # the nested entry is /robot/graph_slam_backend: not the node in the root namespace
    assert node_parameters(nested, "graph_slam_backend") == {"max_iterations": 5}
    assert node_parameters(nested, "/robot/graph_slam_backend") == {
        "optimization_period": 3.0, "max_iterations": 5}
    assert "optimization_period" not in node_parameters(nested, "/other/graph_slam_backend")
    with pytest.raises(ConfigError, match="no entry applies to node '/graph_slam_backend'"):
        node_parameters({"my_slam": {"ros__parameters": {}}}, "graph_slam_backend")
    with pytest.raises(ConfigError, match="segment 'graph_slam_\\*'"):  # rcl refuses it too
        node_parameters({"/graph_slam_*": {"ros__parameters": {}}})


def test_unknown_keys_are_still_refused(tmp_path):
    path = _write(tmp_path, {"/**": {"ros__parameters": {"no_such_parameter": 1}}})
    with pytest.raises(ConfigError, match="unknown parameter"):
        load_parameters(path)


def test_cli_node_name_with_a_dump_file(tmp_path):
    graph, truth = simulate_source("manhattan", 30, seed=2)
    made = write_bag(graph, tmp_path / "bag", MakeBagConfig(rate_hz=5.0), truth)
    dump = {"/ns/my_backend": {"ros__parameters": {
        **made.backend_config().__dict__, "use_sim_time": True,
        "qos_overrides": {"/odometry": {"subscription": {"depth": 50}}}}}}
    path = _write(tmp_path, dump)
    base = [sys.executable, "-m", "graph_slam_backend.replay", str(made.path), "--params",
            str(path), "--no-png", "--no-bag"]
    refused = subprocess.run(base + ["--out", str(tmp_path / "a")], capture_output=True,
                             text=True, cwd=REPO)
    assert refused.returncode == 2 and "--node-name" in refused.stderr
    done = subprocess.run(base + ["--out", str(tmp_path / "b"), "--node-name", "/ns/my_backend"],
                          capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert done.stderr.count("do not apply offline") == 1
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["keyframes"] == 30
