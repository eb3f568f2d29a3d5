"""Node and replay read a parameters file alike: the node (rcl) and our one reader, same files.

Each file below mixes what rcl's parser and its override rules decide: the root namespace of
a key without one, nested namespaces, ``*`` (one segment) and ``**`` (any number, none too),
and the order of the sections (a later one overrides an earlier one, a wildcard included).
A child process starts the real :class:`~graph_slam_backend.ros.node.BackendNode` in several
namespaces on each file (``--ros-args --params-file``, one rclpy context per file) and prints
the configuration the node builds from its parameters; replay's reader
(:func:`~graph_slam_backend.bags.replay.replay_params.load_parameters`, through
:func:`~graph_slam_backend.params.parameters_file.node_parameters`) must give the same.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from graph_slam_backend.bags.replay.replay_params import load_parameters  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

#: File text, the namespaces the node is started in.
FILES = {
    "own_then_wildcards": ("""
graph_slam_backend:
  ros__parameters:
    keyframe_distance: 1.5
    keyframe_angle: 0.3
/**:
  ros__parameters:
    keyframe_distance: 2.5
robot:
  graph_slam_backend:
    ros__parameters:
      keyframe_angle: 0.4
/robot/*:
  ros__parameters:
    max_iterations: 7
/*/graph_slam_backend:
  ros__parameters:
    tick_max_iterations: 3
/other:
  ros__parameters:
    keyframe_distance: 9.0
""", ["/", "/robot", "/a/b"]),
    "wildcard_shapes": ("""
/**/graph_slam_backend:
  ros__parameters:
    max_iterations: 11
/*:
  ros__parameters:
    tick_max_iterations: 4
/robot/**:
  ros__parameters:
    keyframe_distance: 3.5
/**/robot/*:
  ros__parameters:
    keyframe_angle: 0.7
/a/**/graph_slam_backend:
  ros__parameters:
    keyframe_time: 5.0
""", ["/", "/robot", "/x/robot", "/robot/x", "/a", "/a/b/c"]),
    "wildcards_then_own": ("""
/**:
  ros__parameters:
    keyframe_distance: 2.5
    max_iterations: 9
    map_frame: world
graph_slam_backend:
  ros__parameters:
    keyframe_distance: 1.5
/**/graph_slam_backend:
  ros__parameters:
    max_iterations: 8
""", ["/", "/robot"]),
    "one_node_twice": ("""
/robot/graph_slam_backend:
  ros__parameters:
    keyframe_distance: 1.0
/**:
  ros__parameters:
    keyframe_distance: 2.0
robot:
  graph_slam_backend:
    ros__parameters:
      keyframe_distance: 3.0
""", ["/robot", "/"]),
}

NODE_PROCESS = """
import dataclasses, json, sys
import rclpy
from rclpy.context import Context
from rclpy.signals import SignalHandlerOptions
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.params.parameter_table import parameter_descriptors
from graph_slam_backend.ros.node import BackendNode

names = [d.name for d in parameter_descriptors()]
out = {}
for path, namespaces in json.loads(sys.argv[1]).items():
    context = Context()
    rclpy.init(args=["--ros-args", "--params-file", path], context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    out[path] = {}
    for namespace in namespaces:
        node = BackendNode(namespace=namespace, context=context)
        config = BackendConfig(**{n: node.get_parameter(n).value for n in names})
        out[path][namespace] = dataclasses.asdict(config)
        node.destroy_node()
    rclpy.shutdown(context=context)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def node_configs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, dict]]:
    """What the node builds from each file in each namespace: ``{path: {namespace: fields}}``."""
    folder = tmp_path_factory.mktemp("parameters_files")
    wanted = {}
    for name, (text, namespaces) in FILES.items():
        path = folder / f"{name}.yaml"
        path.write_text(text)
        wanted[str(path)] = namespaces
    done = subprocess.run([sys.executable, "-c", NODE_PROCESS, json.dumps(wanted)],
                          capture_output=True, text=True, cwd=REPO, env=dict(os.environ),
                          timeout=240)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name", list(FILES))
def test_replay_reads_each_file_as_the_node_in_every_namespace(node_configs, name):
    path = next(p for p in node_configs if Path(p).stem == name)
    for namespace, fields in node_configs[path].items():
        full_name = namespace.rstrip("/") + "/graph_slam_backend"
        config, _ = load_parameters(path, full_name)
        assert json.loads(json.dumps(dataclasses.asdict(config))) == fields, (name, namespace)


def test_the_files_tell_the_rules_apart(node_configs):
    """The files are not trivially alike: each rule changes some node's value."""
    by_name = {Path(p).stem: v for p, v in node_configs.items()}
    first = by_name["own_then_wildcards"]
    assert first["/"]["keyframe_distance"] == 2.5  # the wildcard written later wins
    assert first["/"]["keyframe_angle"] == 0.3  # robot: graph_slam_backend is not the root's
    assert first["/robot"]["keyframe_angle"] == 0.4 and first["/robot"]["max_iterations"] == 7
    assert first["/robot"]["tick_max_iterations"] == 3 != first["/"]["tick_max_iterations"]
    shapes = by_name["wildcard_shapes"]
    assert shapes["/"]["max_iterations"] == 11  # ** matches no segment too
    assert shapes["/"]["tick_max_iterations"] == 4 != shapes["/robot"]["tick_max_iterations"]
    assert shapes["/x/robot"]["keyframe_angle"] == 0.7 != shapes["/robot/x"]["keyframe_angle"]
    assert by_name["wildcards_then_own"]["/"]["keyframe_distance"] == 1.5
    assert by_name["one_node_twice"]["/robot"]["keyframe_distance"] == 3.0
