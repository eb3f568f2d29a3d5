"""The shipped Foxglove layout names only topics that exist (no mocks).

``config/foxglove_layout.json`` (installed to ``share/graph_slam_backend/config``) is read
panel by panel and every topic it names is collected: the 3D panel's topics, the Map
panel's, the Diagnostics panels' ``topicToRender``, the topic of each Plot path and of the
raw-messages panel.  Each must be one that the node publishes (the real node created in
this process with rclpy, its publishers as its own graph reports them) or one that a
replay's output bag holds (a short simulated bag replayed, the output bag read with
``rosbags``), unless it is listed in :data:`FUTURE` with the reason it does not exist yet;
a future topic that does exist (the work that brings it has landed) fails too, so the list
stays true.  The Plot of the optimizer reads ``/diagnostics`` values by status name and
key: those are checked against what the node's diagnostics report builds.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.signals import SignalHandlerOptions  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from simulated_bags import manhattan_bag  # noqa: E402

from graph_slam_backend.bags.replay.replay import ReplayOptions, replay  # noqa: E402
from graph_slam_backend.params.config import BackendConfig  # noqa: E402
from graph_slam_backend.ros.diagnostics import DiagnosticsReport, Limits  # noqa: E402
from graph_slam_backend.ros.node import NODE_NAME, BackendNode  # noqa: E402

LAYOUT = Path(__file__).resolve().parent.parent / "config" / "foxglove_layout.json"
#: Topics the layout names that nothing publishes yet, and why.
FUTURE = {
    "/fix_filtered": "the corrected pose as sensor_msgs/NavSatFix: the GPS work of issue 22 "
                     "(depends on issue 21's variables beyond poses), not in the node yet",
    "/gps/fix": "the GPS input (sensor_msgs/NavSatFix) of the same work: neither subscribed "
                "by the node nor in a simulated bag yet",
}
#: A message path's topic: up to the first field, slice or filter.
TOPIC_OF_PATH = re.compile(r"^(/[^.\[{]*)")


def path_topic(path: str) -> str:
    found = TOPIC_OF_PATH.match(path)
    assert found, f"message path {path!r} does not start with a topic"
    return found.group(1)


def panel_topics(panel_id: str, config: dict[str, Any]) -> set[str]:
    """The topics one panel's configuration names (a panel type not known here fails)."""
    kind = panel_id.partition("!")[0]
    if kind == "3D":
        return set(config["topics"])
    if kind == "map":
        return (set(config["topicColors"]) | set(config["disabledTopics"])
                | ({config["followTopic"]} if config["followTopic"] else set()))
    if kind in ("DiagnosticSummary", "DiagnosticStatusPanel"):
        return {config["topicToRender"]}
    if kind == "Plot":
        return {path_topic(p["value"]) for p in config["paths"]}
    if kind == "RawMessages":
        return {path_topic(config["topicPath"])}
    raise AssertionError(f"panel {panel_id}: type {kind!r} not read by this test")


def layout() -> dict[str, Any]:
    return json.loads(LAYOUT.read_text(encoding="utf-8"))


def layout_topics() -> dict[str, set[str]]:
    """``{topic: panels naming it}``."""
    out: dict[str, set[str]] = {}
    for panel_id, config in layout()["configById"].items():
        for topic in panel_topics(panel_id, config):
            out.setdefault(topic, set()).add(panel_id)
    return out


def layout_panels(tree: Any) -> set[str]:
    """The panel ids placed in the layout tree."""
    if isinstance(tree, str):
        return {tree}
    return layout_panels(tree["first"]) | layout_panels(tree["second"])


@pytest.fixture(scope="module")
def node_topics(ros_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory,
                ) -> set[str]:
    """The topics the node publishes, from its own graph (rclpy, real DDS participant)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ROS_HOME", str(tmp_path_factory.mktemp("ros_home")))  # no save is made
    context = rclpy.context.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = BackendNode(context=context)
        try:
            found = node.get_publisher_names_and_types_by_node(node.get_name(),
                                                              node.get_namespace())
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
        mp.undo()
    return {topic for topic, _ in found}


@pytest.fixture(scope="module")
def bag_topics(tmp_path_factory: pytest.TempPathFactory) -> set[str]:
    """The topics of the output bag of a short replay (read with rosbags)."""
    base = tmp_path_factory.mktemp("layout_replay")
    made = manhattan_bag(base, 60, seed=3, rate_hz=10.0)
    out = base / "out"
    replay(made.path, made.backend_config(optimization_period=2.0),
           options=ReplayOptions(out_dir=out, quiet=True, write_png=False))
    with AnyReader([out / "output_bag"]) as reader:
        return {connection.topic for connection in reader.connections}


def test_every_panel_is_placed_and_the_panels_asked_for_are_there() -> None:
    doc = layout()
    assert layout_panels(doc["layout"]) == set(doc["configById"])
    kinds = {panel_id.partition("!")[0] for panel_id in doc["configById"]}
    assert {"3D", "map", "DiagnosticSummary", "Plot"} <= kinds, kinds
    three_d = doc["configById"]["3D!map"]["topics"]
    assert {"/optimized_path", "/graph_markers", "/tf"} <= set(three_d)


def test_every_topic_named_exists_on_the_node_or_in_the_replay_bag(
        node_topics: set[str], bag_topics: set[str]) -> None:
    named = layout_topics()
    existing = node_topics | bag_topics
    missing = {t: sorted(p) for t, p in named.items() if t not in existing and t not in FUTURE}
    assert not missing, (f"the layout names topics that neither the node ({sorted(node_topics)}) "
                         f"nor the replay bag ({sorted(bag_topics)}) has: {missing}")
    assert "/diagnostics" in node_topics and "/diagnostics" in named
    assert "/fix_filtered" in named  # the Map panel's fixes, once they exist


def test_future_topics_are_named_and_do_not_exist_yet(node_topics: set[str],
                                                      bag_topics: set[str]) -> None:
    named = layout_topics()
    for topic, reason in FUTURE.items():
        assert topic in named, f"{topic}: listed as future but not in the layout"
        assert topic not in node_topics | bag_topics, (
            f"{topic} exists now ({reason}): take it off FUTURE")


def test_the_optimizer_plot_reads_values_the_diagnostics_carry() -> None:
    """The Plot's filters name the optimizer status and keys the node's report builds."""
    statuses = DiagnosticsReport(NODE_NAME).statuses({}, Limits.from_config(BackendConfig()))
    keys = {s.name: {k for k, _ in s.values} for s in statuses}
    plot = layout()["configById"]["Plot!optimizer"]
    for path in plot["paths"]:
        filters = re.findall(r'\{(\w+)=="([^"]+)"\}', path["value"])
        assert [f for f, _ in filters] == ["name", "key"], path["value"]
        (_, name), (_, key) = filters
        assert name in keys and key in keys[name], (name, key, keys)
    assert {re.findall(r'key=="(\w+)"', p["value"])[0] for p in plot["paths"]} == {
        "chi2", "tick_ms"}
    status = layout()["configById"]["DiagnosticStatusPanel!optimizer"]
    assert status["selectedName"] in keys and status["selectedHardwareId"] == f"/{NODE_NAME}"
