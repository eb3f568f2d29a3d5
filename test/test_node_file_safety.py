"""What a participant in the ROS domain can do to the node's files, over DDS (no mocks).

The node runs as its own process (``ros2 run``) with ``graph_file`` in a folder of its own
(``maps/``) and autosave every second; this process is another participant with no
credentials: it publishes odometry, sets parameters and calls services.  The tests build on
each other in file order:

* a run-time change of ``graph_file`` is refused with how to change it (restart), and no
  file outside ``maps/`` is created or changed (saves still go to ``maps/map.g2o``);
* ``~/reset`` followed by autosaves of a new map leaves the pre-reset map in an archive
  beside ``graph_file`` that ``optimize`` reads (``map.g2o`` and ``map.g2o.prev`` hold the
  new map, as in the report that filed the issue);
* a foreign file put at ``graph_file`` is never overwritten: not by ``~/save_graph``, not
  by autosave (counted, one error logged), not by the save at shutdown (the map goes to an
  archive instead), and a node started on it exits with status 2, the file unchanged;
* a node started with ``graph_file`` set to the archive resumes the pre-reset map.
"""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import ros_harness  # noqa: E402
from rclpy.parameter import Parameter, parameter_value_to_python  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from ros_harness import NODE, NodeProcess  # noqa: E402

import msg_adapters  # noqa: E402
from graph_slam_backend.backend import Backend  # noqa: E402
from graph_slam_backend.backend.reset_archives import archives  # noqa: E402
from graph_slam_backend.params.config import BackendConfig  # noqa: E402

T0_NS = 1_000_000_000_000
DT_NS = 100_000_000
TYPES = msg_adapters.RclpyTypes()
COVARIANCE = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-5])
BEFORE_RESET = 20  # keyframes of the map that ~/reset clears
USER_DATA = "shopping list: milk, eggs\n"
PARAMS = ("mode:=2d", "keyframe_distance:=0.0", "keyframe_angle:=0.0",
          "optimization_period:=0.5", "odometry_timeout:=0.0")


def start(installed_prefix: Any, base: Path, log: str, graph_file: Path,
          *extra: str) -> NodeProcess:
    node = ros_harness.start_node(installed_prefix, base / log,
                                  [*PARAMS, f"graph_file:={graph_file}", *extra])
    node.graph_file = graph_file
    return node


def tree(folder: Path, skip: set[Path]) -> dict[str, tuple[int, int, bytes]]:
    """Every file under ``folder`` but ``skip`` (and what is under them): name -> state."""
    out = {}
    for path in sorted(folder.rglob("*")):
        if path in skip or any(part in skip for part in path.parents) or not path.is_file():
            continue
        stat = path.stat()
        out[str(path.relative_to(folder))] = (stat.st_mtime_ns, stat.st_ino, path.read_bytes())
    return out


def files_of(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("node_file_safety")
    (base / "maps").mkdir()
    (base / "elsewhere").mkdir()
    (base / "elsewhere" / "notes.txt").write_text(USER_DATA)
    return base


@pytest.fixture(scope="module")
def node(installed_prefix: Any, base: Path) -> Iterator[NodeProcess]:
    with start(installed_prefix, base, "node.log", base / "maps" / "map.g2o",
               "autosave_period:=1.0") as proc:
        yield proc


def publish_odometry(client: ros_harness.Client, node: NodeProcess, first: int,
                     count: int) -> None:
    """``count`` messages 0.1 m apart from message ``first``; every one is a keyframe."""
    publisher = client.input_publisher("odometry")
    try:
        client.wait_matched(publisher, node)
        for k in range(first, first + count):
            publisher.publish(msg_adapters.make_pose_with_covariance_stamped(
                TYPES, T0_NS + k * DT_NS, "odom", [0.1 * k, 0, 0, 0, 0, 0, 1], COVARIANCE))
        client.flush(publisher)
    finally:
        client.node.destroy_publisher(publisher)


def test_a_run_time_graph_file_change_is_refused_and_writes_nowhere(
        client: ros_harness.Client, node: NodeProcess, base: Path) -> None:
    publish_odometry(client, node, 0, BEFORE_RESET)
    client.wait_stats(node, lambda s: s["keyframes"] == BEFORE_RESET and s["saves"] >= 1,
                      "the map and its first autosave")
    outside = tree(base, {base / "maps", node.log})
    params = AsyncParameterClient(client.node, NODE)
    client.spin_until(params.services_are_ready, client.discovery_s, "parameter services", node)
    for target in (base / "elsewhere" / "notes.txt", base / "elsewhere" / "new.g2o"):
        future = params.set_parameters([Parameter("graph_file", value=str(target))])
        client.spin_until(future.done, 10.0, "set_parameters graph_file", node)
        result = future.result().results[0]
        assert not result.successful
        assert result.reason.startswith("graph_file: read-only while the node runs"), result
        assert "restart the node" in result.reason and "-p graph_file:=" in result.reason
    future = params.get_parameters(["graph_file"])
    client.spin_until(future.done, 10.0, "get_parameters graph_file", node)
    assert parameter_value_to_python(future.result().values[0]) == str(node.graph_file)

    response = client.call("save_graph", node)
    assert response.success and str(node.graph_file) in response.message, response.message
    assert tree(base, {base / "maps", node.log}) == outside  # nothing created or changed
    assert not (base / "elsewhere" / "new.g2o").exists()


def test_reset_keeps_the_map_in_an_archive_that_later_autosaves_leave(
        client: ros_harness.Client, node: NodeProcess, base: Path,
        installed_prefix: Any) -> None:
    response = client.call("reset", node)
    assert response.success, response.message
    (archive,) = archives(node.graph_file)
    assert archive.parent == base / "maps" and archive.name.startswith("map.20")
    assert f"-p graph_file:={archive}" in response.message
    assert f"optimize {archive}" in response.message
    archived = {name: data for name, data in files_of(base / "maps").items()
                if name.startswith(archive.name)}
    assert set(archived) == {archive.name, archive.name + ".json"}
    stats = client.stats(node)
    assert stats["keyframes"] == 0 and stats["archives_written"] == 1, stats
    assert stats["service_calls_reset"] == 1 and stats["service_calls_save_graph"] == 1, stats
    saves = stats["saves"]

    publish_odometry(client, node, 1000, 3)  # a new map, autosaved twice
    client.wait_stats(node, lambda s: s["keyframes"] == 3 and s["saves"] > saves,
                      "the new map's first autosave")
    saves = client.stats(node)["saves"]
    publish_odometry(client, node, 1003, 2)
    client.wait_stats(node, lambda s: s["keyframes"] == 5 and s["saves"] > saves,
                      "the new map's second autosave")
    config = BackendConfig(mode="2d")
    assert Backend.load(node.graph_file, config).num_keyframes == 5
    assert Backend.load(archive, config).num_keyframes == BEFORE_RESET
    assert {name: data for name, data in files_of(base / "maps").items()
            if name.startswith(archive.name)} == archived
    assert f"archived in {archive}" in node.output() and "caller unknown" in node.output()

    optimize = subprocess.run([str(installed_prefix.ros2_run("optimize")), str(archive),
                               "--json"], env=installed_prefix.env, capture_output=True,
                              text=True, timeout=120)
    assert optimize.returncode == 0, optimize.stderr
    assert f'"vertices": {BEFORE_RESET}' in optimize.stdout, optimize.stdout


def test_a_foreign_file_at_graph_file_is_never_overwritten(
        client: ros_harness.Client, node: NodeProcess, base: Path,
        installed_prefix: Any) -> None:
    placed = base / "maps" / "placed.tmp"
    placed.write_text(USER_DATA)
    os.replace(placed, node.graph_file)  # the user's file, where the map was
    before = files_of(base / "maps")
    refused = client.stats(node)["saves_refused_foreign"]

    response = client.call("save_graph", node)
    assert not response.success and "is not a save of this back-end" in response.message
    assert "never overwritten" in response.message and "stays in memory" in response.message
    publish_odometry(client, node, 1005, 2)  # changes to autosave
    stats = client.wait_stats(node, lambda s: s["saves_refused_foreign"] >= refused + 2,
                              "refused autosaves")
    assert stats["keyframes"] == 7, stats  # the map stays in memory
    assert files_of(base / "maps") == before
    assert node.output().count("logged once; every refused save is counted") == 1

    assert node.stop(signal.SIGINT) == 0, node.tail()
    assert files_of(base / "maps").items() >= before.items()  # nothing replaced
    rescued = archives(node.graph_file)[-1]
    assert Backend.load(rescued, BackendConfig(mode="2d")).num_keyframes == 7
    assert f"the map (7 keyframes) is in {rescued} instead" in node.output()

    after_shutdown = files_of(base / "maps")
    again = start(installed_prefix, base, "foreign_start.log", node.graph_file)
    try:
        assert again.process.wait(60) == 2, again.tail()
    finally:
        again.kill()
    assert "not a g2o file this back-end saved" in again.output(), again.tail()
    assert files_of(base / "maps") == after_shutdown
    assert node.graph_file.read_text() == USER_DATA


def test_the_node_resumes_from_the_reset_archive(
        client: ros_harness.Client, installed_prefix: Any, base: Path) -> None:
    archive = archives(base / "maps" / "map.g2o")[0]
    kept = archive.read_bytes()
    proc = start(installed_prefix, base, "resume.log", archive)
    try:
        stats = client.wait_stats(proc, lambda s: s["keyframes"] == BEFORE_RESET,
                                  "the archived map")
        assert stats["edges"] == BEFORE_RESET - 1, stats
        assert f"resumed from {archive}" in proc.output()
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.tail()
    assert archive.read_bytes() == kept  # no autosave: the archive is as it was

