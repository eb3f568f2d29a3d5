"""launch/backend.launch.py names only what exists: executables, parameters, topics, arguments.

No registry this project can reach has the ``launch`` / ``launch_ros`` packages, so the file
is checked as source (compiled, then read with ``ast``) against the real names: the ROS
executables in setup.py, the parameter table, the node's name and subscriptions in
``ros/node.py``. That it is installed is checked in test_install_layout.py (pip) and
test_colcon_build.py (colcon).
"""

from __future__ import annotations

import ast
import runpy
from pathlib import Path

import pytest

from graph_slam_backend.params.parameter_table import ROS_BUILTIN_PARAMETERS, parameter_descriptors

REPO_ROOT = Path(__file__).resolve().parent.parent
LAUNCH_FILE = REPO_ROOT / "launch" / "backend.launch.py"


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _constants(tree: ast.Module) -> dict[str, object]:
    """Module-level ``NAME = <literal>`` assignments."""
    out = {}
    for stmt in tree.body:
        if isinstance(stmt, ast.Assign) and len(stmt.targets) == 1:
            target = stmt.targets[0]
            if isinstance(target, ast.Name):
                try:
                    out[target.id] = ast.literal_eval(stmt.value)
                except ValueError:
                    pass
    return out


def _value(node: ast.expr, constants: dict[str, object]) -> object:
    """A literal, or a module-level constant named by ``node``."""
    if isinstance(node, ast.Name):
        assert node.id in constants, f"{node.id} is not a module-level constant"
        return constants[node.id]
    return ast.literal_eval(node)


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [
        node for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == name
    ]


def _keywords(call: ast.Call) -> dict[str, ast.expr]:
    return {kw.arg: kw.value for kw in call.keywords if kw.arg is not None}


@pytest.fixture(scope="module")
def launch_tree() -> ast.Module:
    return _tree(LAUNCH_FILE)


@pytest.fixture(scope="module")
def node_call(launch_tree: ast.Module) -> ast.Call:
    calls = _calls(launch_tree, "Node")
    assert len(calls) == 1, "the launch file starts exactly one node"
    return calls[0]


@pytest.fixture(scope="module")
def declared_arguments(launch_tree: ast.Module) -> dict[str, dict[str, ast.expr]]:
    out = {}
    for call in _calls(launch_tree, "DeclareLaunchArgument"):
        name = ast.literal_eval(call.args[0])
        assert name not in out, f"launch argument {name} declared twice"
        out[name] = _keywords(call)
    return out


def test_compiles() -> None:
    compile(LAUNCH_FILE.read_text(), str(LAUNCH_FILE), "exec")


def test_starts_an_existing_executable_of_this_package(
    launch_tree: ast.Module, node_call: ast.Call
) -> None:
    setup_constants = _constants(_tree(REPO_ROOT / "setup.py"))
    node_constants = _constants(_tree(REPO_ROOT / "graph_slam_backend" / "ros" / "node.py"))
    constants = _constants(launch_tree)
    keywords = _keywords(node_call)
    assert _value(keywords["package"], constants) == setup_constants["PACKAGE"]
    assert _value(keywords["executable"], constants) in setup_constants["ROS_EXECUTABLES"]
    assert _value(keywords["executable"], constants) == "node"
    # The node's own name, so a params file keyed `graph_slam_backend:` applies too.
    assert _value(keywords["name"], constants) == node_constants["NODE_NAME"]


def test_parameters_are_in_the_table(node_call: ast.Call) -> None:
    parameters = _keywords(node_call)["parameters"]
    assert isinstance(parameters, ast.List)
    names = {d.name for d in parameter_descriptors()} | ROS_BUILTIN_PARAMETERS
    overrides = [key for item in parameters.elts if isinstance(item, ast.Dict)
                 for key in item.keys]
    for key in overrides:
        assert ast.literal_eval(key) in names, f"{ast.literal_eval(key)}: not a parameter"
    files = [item for item in parameters.elts if not isinstance(item, ast.Dict)]
    assert [_launch_configuration_name(item) for item in files] == ["params_file"]


def _launch_configuration_name(node: ast.expr) -> str | None:
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
        if node.func.id == "LaunchConfiguration":
            return ast.literal_eval(node.args[0])
    return None


def test_remaps_only_the_node_subscriptions(node_call: ast.Call) -> None:
    subscribed = set()  # topic literals of the node's subscriptions (ros/ creates them)
    for module in sorted((REPO_ROOT / "graph_slam_backend" / "ros").glob("*.py")):
        for call in ast.walk(_tree(module)):
            if not isinstance(call, ast.Call) or len(call.args) < 2:
                continue
            name = getattr(call.func, "attr", getattr(call.func, "id", None))
            topic = call.args[1]
            if name in ("create_subscription", "_subscribe") and isinstance(
                    topic, ast.Constant) and isinstance(topic.value, str):
                subscribed.add(topic.value)
    remappings = _keywords(node_call)["remappings"]
    sources = [ast.literal_eval(pair.elts[0]) for pair in remappings.elts]
    assert sorted(sources) == sorted(subscribed) == ["loop_closure", "odometry"]
    targets = [_launch_configuration_name(pair.elts[1]) for pair in remappings.elts]
    assert targets == [f"{source}_topic" for source in sources]


def test_every_launch_configuration_is_declared_and_used(
    launch_tree: ast.Module, declared_arguments: dict[str, dict[str, ast.expr]]
) -> None:
    used = {
        _launch_configuration_name(call) for call in _calls(launch_tree, "LaunchConfiguration")
    }
    assert used == set(declared_arguments)
    assert {"params_file", "namespace", "odometry_topic", "loop_closure_topic"} <= used


def test_arguments_have_defaults_and_descriptions(
    declared_arguments: dict[str, dict[str, ast.expr]]
) -> None:
    docstring = ast.get_docstring(_tree(LAUNCH_FILE))
    for name, keywords in declared_arguments.items():
        assert {"default_value", "description"} <= keywords.keys(), name
        assert name in docstring, f"the module docstring does not document {name}"
        if "choices" in keywords and isinstance(keywords["default_value"], ast.Constant):
            default = ast.literal_eval(keywords["default_value"])
            assert default in ast.literal_eval(keywords["choices"]), name


def test_imports_without_launch_installed() -> None:
    """Only ``generate_launch_description`` needs launch / launch_ros."""
    module = runpy.run_path(str(LAUNCH_FILE))
    assert callable(module["generate_launch_description"])
    assert callable(module["default_params_file"])

