"""BackendConfig: defaults, validation, parameter table and ROS parameters YAML loading."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import yaml

from graph_slam_backend.params.config import BackendConfig, ConfigError
from graph_slam_backend.params.parameter_table import config_from_parameters, parameter_descriptors
from graph_slam_backend.params.parameters_file import (
    config_from_yaml_dict,
    load_config,
    parameters_yaml,
)

CONFIG_YAML = Path(__file__).resolve().parent.parent / "config" / "backend.yaml"


def test_defaults_are_valid():
    config = BackendConfig()
    config.validate()
    assert config.mode in ("2d", "3d")
    assert config.keyframe_distance > 0 and config.keyframe_angle > 0
    assert config.keyframe_time == 0.0
    assert config.odometry_covariance == "delta"
    assert config.unknown_covariance_loop == "reject"
    assert config.unknown_covariance_odometry == "default"
    assert (config.loop_closure_kernel, config.loop_closure_kernel_width) == ("dcs", 10.0)
    assert config.odometry_kernel == "none"
    assert config.loop_closure_max_error > 0 and config.loop_closure_verify


def test_kernel_choices_match_the_solver():
    from graph_slam_backend.params.config import KERNELS as CONFIG_KERNELS
    from graph_slam_backend.solver.kernels import KERNELS

    assert CONFIG_KERNELS == KERNELS
    for name in KERNELS:
        assert BackendConfig(loop_closure_kernel=name, odometry_kernel=name)
    assert BackendConfig(loop_closure_max_error=0.0).loop_closure_max_error == 0.0
    assert BackendConfig(closure_future_seconds=math.inf).closure_future_seconds == math.inf


def test_descriptors_cover_every_field_with_description():
    descriptors = parameter_descriptors()
    names = [d.name for d in descriptors]
    assert names == [f.name for f in dataclasses.fields(BackendConfig)]
    defaults = BackendConfig()
    for name, default, description in descriptors:  # unpacks as a triple
        assert default == getattr(defaults, name)
        assert isinstance(description, str) and len(description) > 10
        assert type(default) in (str, float, int, bool, list)
        if isinstance(default, list):
            assert all(isinstance(v, float) for v in default)  # ROS double[]


def test_descriptor_defaults_are_fresh_copies():
    a = parameter_descriptors()
    a[[d.name for d in a].index("odometry_stddev")].default.append(1.0)
    assert len(BackendConfig().odometry_stddev) == 6
    assert len(parameter_descriptors()[[d.name for d in a].index("odometry_stddev")].default) == 6


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"keyframe_distance": -0.1}, "keyframe_distance"),
        ({"keyframe_angle": -1.0}, "keyframe_angle"),
        ({"keyframe_time": -1.0}, "keyframe_time"),
        ({"keyframe_distance": float("nan")}, "keyframe_distance"),
        ({"keyframe_time": float("inf")}, "keyframe_time"),
        ({"mode": "4d"}, "mode"),
        ({"odometry_covariance": "relative"}, "odometry_covariance"),
        ({"unknown_covariance_loop": "ignore"}, "unknown_covariance_loop"),
        ({"unknown_covariance_odometry": "maybe"}, "unknown_covariance_odometry"),
        ({"solver_algorithm": "sgd"}, "solver_algorithm"),
        ({"resume_odometry": "guess"}, "resume_odometry"),
        ({"odometry_stddev": [0.1] * 5}, "odometry_stddev"),
        ({"odometry_stddev": [0.1, 0.1, 0.1, 0.1, 0.1, 0.0]}, "odometry_stddev[5]"),
        ({"loop_default_stddev": [0.1, -0.1, 0.1, 0.1, 0.1, 0.1]}, "loop_default_stddev[1]"),
        ({"closure_queue_size": -1}, "closure_queue_size"),
        ({"closure_queue_size": 2.5}, "closure_queue_size"),
        ({"odometry_history_size": 1}, "odometry_history_size"),
        ({"odometry_history_seconds": 0.0}, "odometry_history_seconds"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"relative_covariance_floor": 0.0}, "relative_covariance_floor"),
        ({"min_variance": 1.0, "max_variance": 0.5}, "min_variance"),
        ({"optimization_period": 0.0}, "optimization_period"),
        ({"publish_tf": 1}, "publish_tf"),
        ({"map_frame": ""}, "map_frame"),
        ({"map_frame": "/map"}, "map_frame"),
        ({"odom_frame": "map"}, "distinct"),
        ({"keyframe_distance": "far"}, "keyframe_distance"),
        ({"keyframe_distance": True}, "keyframe_distance"),
        ({"loop_closure_kernel": "tukey"}, "loop_closure_kernel"),
        ({"odometry_kernel": "DCS"}, "odometry_kernel"),
        ({"loop_closure_kernel_width": 0.0}, "loop_closure_kernel_width"),
        ({"loop_closure_kernel_width": float("inf")}, "loop_closure_kernel_width"),
        ({"odometry_kernel_width": -1.0}, "odometry_kernel_width"),
        ({"loop_closure_max_error": -1.0}, "loop_closure_max_error"),
        ({"loop_closure_max_error": float("nan")}, "loop_closure_max_error"),
        ({"loop_closure_verify": "yes"}, "loop_closure_verify"),
        ({"closure_future_seconds": -0.5}, "closure_future_seconds"),
        ({"max_translation": 0.0}, "max_translation"),
    ],
)
def test_bad_values_refused_with_message(changes, fragment):
    with pytest.raises(ConfigError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
        BackendConfig(**changes)


def test_replace_validates():
    config = BackendConfig()
    assert config.replace(mode="3d").dim == 3
    with pytest.raises(ConfigError, match="keyframe_distance"):
        config.replace(keyframe_distance=-1.0)


def test_types_are_normalized():
    config = BackendConfig(
        keyframe_time=2, closure_queue_size=5.0, odometry_stddev=(1, 2, 3, 4, 5, 6)
    )
    assert isinstance(config.keyframe_time, float) and config.keyframe_time == 2.0
    assert isinstance(config.closure_queue_size, int) and config.closure_queue_size == 5
    assert config.odometry_stddev == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert BackendConfig(keyframe_distance=math.inf).keyframe_distance == math.inf


def test_from_dict_and_unknown_names():
    config = config_from_parameters({"mode": "3d", "use_sim_time": True})
    assert config.mode == "3d"
    with pytest.raises(ConfigError, match="keyframe_dist: unknown parameter"):
        config_from_parameters({"keyframe_dist": 1.0})
    assert config_from_parameters({"keyframe_dist": 1.0}, strict=False) == BackendConfig()
    assert config_from_parameters(BackendConfig(mode="3d").to_dict()) == BackendConfig(mode="3d")


def test_config_yaml_file_gives_defaults_and_lists_every_parameter():
    assert load_config(CONFIG_YAML) == BackendConfig()
    assert load_config(CONFIG_YAML, node_name="graph_slam_backend") == BackendConfig()
    data = yaml.safe_load(CONFIG_YAML.read_text())
    params = data["/**"]["ros__parameters"]
    assert set(params) == {f.name for f in dataclasses.fields(BackendConfig)}
    # Every parameter is commented in the file.
    lines = CONFIG_YAML.read_text().splitlines()
    for k, line in enumerate(lines):
        if line.startswith("    ") and not line.lstrip().startswith("#") and ":" in line:
            assert lines[k - 1].lstrip().startswith("#"), f"{line.strip()} has no comment"


def test_shipped_yaml_is_generated_from_the_table():
    """config/backend.yaml is exactly parameters_yaml(): regenerate it with `make config`."""
    assert CONFIG_YAML.read_text() == parameters_yaml(), "run `make config` to regenerate"


def test_generated_yaml_round_trips():
    config = BackendConfig(
        mode="3d", keyframe_distance=math.inf, relative_covariance_floor=1e-7, base_frame="body"
    )
    assert config_from_yaml_dict(yaml.safe_load(parameters_yaml(config))) == config


def test_yaml_node_selection(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(
        "/**:\n  ros__parameters:\n    keyframe_distance: 1.0\n    mode: '3d'\n"
        "/robot/graph_slam_backend:\n  ros__parameters:\n    keyframe_distance: 2.0\n"
        "other_node:\n  ros__parameters:\n    keyframe_distance: 3.0\n"
    )
    config = load_config(path, node_name="/robot/graph_slam_backend")
    assert config.keyframe_distance == 2.0 and config.mode == "3d"
    # a name without a namespace is the node in the root namespace (as rcl reads the key)
    assert load_config(path, node_name="graph_slam_backend").keyframe_distance == 1.0
    assert load_config(path, node_name="other_node").keyframe_distance == 3.0
    assert load_config(path, node_name="/other_node").keyframe_distance == 3.0
    assert load_config(path, node_name="/x/other_node").keyframe_distance == 1.0
    assert load_config(path, node_name="nobody").keyframe_distance == 1.0
    with pytest.raises(ConfigError, match="node_name"):
        load_config(path)


def test_yaml_single_named_node_used_without_node_name(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("backend:\n  ros__parameters:\n    keyframe_angle: 0.1\n")
    assert load_config(path).keyframe_angle == 0.1


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("/**:\n  ros__parameters:\n    keyframe_distance: -1.0\n", "keyframe_distance"),
        ("/**:\n  ros__parameters:\n    mode: 2.5d\n", "mode"),
        ("/**:\n  ros__parameters:\n    typo_param: 1\n", "typo_param"),
        ("/**:\n  parameters:\n    mode: 3d\n", "ros__parameters"),
        ("- a\n- b\n", "top level"),
        ("/**: [unbalanced\n", "invalid YAML"),
    ],
)
def test_bad_yaml_refused(tmp_path, text, fragment):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=fragment):
        load_config(path)


def test_missing_file_refused(tmp_path):
    with pytest.raises(ConfigError, match="parameters file"):
        load_config(tmp_path / "missing.yaml")


def test_positive_parameters_refuse_zero_with_message():
    with pytest.raises(ConfigError, match=r"min_variance: must be > 0\.0 \(got 0\.0\)"):
        BackendConfig(min_variance=0.0)
