"""``/diagnostics`` and ``~/pause`` / ``~/resume`` of the live node, over real DDS (no mocks).

The node runs as its own process (``ros2 run``, one for the module: the tests build on each
other in file order); this process publishes odometry and listens to ``/diagnostics``
through an rclpy node of its own, waiting for matched peers and for the messages asked for
(never a fixed sleep).

* Before any odometry the odometry status is WARN ("no message received yet"); while
  odometry streams in it is OK with a rate; when it stops it turns WARN after
  ``odometry_timeout`` and ERROR after ``odometry_error_timeout``, and OK again when it
  comes back.  The optimizer status carries the latest chi2 and tick latency as numbers.
* ``~/pause``: odometry and loop closures are counted (``odometry_paused``,
  ``closures_paused``) and the graph, the path and the edges stay exactly as they were; the
  optimizer status says paused (WARN).  ``~/resume``: the next messages are added, chained
  to the last one taken (no new segment, no held message, the pause not counted as lost
  messages) although the robot moved 6 m meanwhile.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import ros_harness  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from ros_harness import NodeProcess  # noqa: E402

import msg_adapters  # noqa: E402

T0_NS = 1_000_000_000_000
DT_NS = 100_000_000  # 10 Hz
STEP_M = 0.1  # along x per message
TYPES = msg_adapters.RclpyTypes()
COVARIANCE = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-5])
PARAMS = ["mode:=2d", "keyframe_distance:=0.0", "keyframe_angle:=0.0",
          "optimization_period:=0.2", "diagnostics_period:=0.2", "odometry_timeout:=1.0",
          "odometry_error_timeout:=2.5"]
NAME = "graph_slam_backend"
OK, WARN, ERROR = (int.from_bytes(level, "little") for level in
                   (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR))


class Client(ros_harness.Client):
    """The harness client, with ``/diagnostics`` and an odometry publisher."""

    def setup(self) -> None:
        self.arrays: list[Any] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.arrays.append, 10)
        self.odometry = self.input_publisher("odometry")
        self.closures = self.input_publisher("loop_closure")
        self.next_k = 0

    def publish_odometry(self, count: int) -> None:
        for _ in range(count):
            k = self.next_k
            self.odometry.publish(msg_adapters.make_pose_with_covariance_stamped(
                TYPES, T0_NS + k * DT_NS, "odom", [STEP_M * k, 0, 0, 0, 0, 0, 1], COVARIANCE))
            self.next_k += 1

    def statuses(self, array: Any) -> dict[str, Any]:
        return {s.name.removeprefix(f"{NAME}: "): s for s in array.status}

    def wait_status(self, node: NodeProcess, name: str, level: int, what: str,
                    timeout: float = 20.0, while_waiting: Any = None) -> dict[str, Any]:
        """Spin until a ``/diagnostics`` array has status ``name`` at ``level``; return its
        statuses by short name (``while_waiting``: called before each spin)."""
        seen = len(self.arrays)
        found: list[dict[str, Any]] = []

        def arrived() -> bool:
            if while_waiting is not None:
                while_waiting()
            for array in self.arrays[seen:]:
                statuses = self.statuses(array)
                if level_of(statuses[name]) == level:
                    found.append(statuses)
                    return True
            return False

        self.spin_until(arrived, timeout, what, node)
        return found[0]


def level_of(status: Any) -> int:
    return int.from_bytes(status.level, "little")


def values(status: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


@pytest.fixture(scope="module")
def client(ros_env: dict[str, str]) -> Iterator[Client]:
    with ros_harness.ros_client("test_diagnostics_pause_client", Client) as c:
        c.setup()
        yield c


@pytest.fixture(scope="module")
def node(installed_prefix: Any, client: Client, tmp_path_factory: pytest.TempPathFactory
         ) -> Iterator[NodeProcess]:
    base = tmp_path_factory.mktemp("diagnostics_pause")
    params = [*PARAMS, f"graph_file:={base / 'graph.g2o'}"]
    with ros_harness.start_node(installed_prefix, base / "node.log", params) as proc:
        client.wait_matched(client.odometry, proc)
        client.wait_matched(client.closures, proc)
        yield proc


def test_diagnostics_statuses_and_levels_follow_the_odometry(client: Client,
                                                             node: NodeProcess) -> None:
    first = client.wait_status(node, "odometry", WARN, "the first /diagnostics")
    assert set(first) == {"odometry", "loop_closure", "optimizer"}, first
    assert first["odometry"].message == "no message received yet"
    assert first["odometry"].hardware_id == f"/{NAME}"
    assert level_of(first["loop_closure"]) == OK
    assert values(first["optimizer"])["paused"] == "false"
    # streaming at 10 Hz (published from the spin loop): OK, with a rate
    streaming = client.wait_status(
        node, "odometry", OK, "the odometry status OK while odometry streams",
        while_waiting=lambda: client.publish_odometry(1))
    odometry = values(streaming["odometry"])
    assert float(odometry["rate_hz"]) > 0.0 and int(odometry["accepted"]) >= 1, odometry
    assert streaming["odometry"].message.endswith("Hz")
    # stopped: WARN after odometry_timeout (1 s), then ERROR after odometry_error_timeout
    warn = client.wait_status(node, "odometry", WARN, "WARN after the odometry stopped")
    assert warn["odometry"].message.startswith("no message for "), warn["odometry"].message
    error = client.wait_status(node, "odometry", ERROR, "ERROR after odometry_error_timeout")
    silent = float(values(error["odometry"])["silent_s"])
    assert silent >= 2.5, error["odometry"].message
    assert int(values(error["odometry"])["accepted"]) == client.next_k
    # the optimizer ran meanwhile: its chi2 and tick latency are numbers
    optimizer = values(error["optimizer"])
    assert level_of(error["optimizer"]) == OK, error["optimizer"].message
    assert float(optimizer["chi2"]) >= 0.0 and float(optimizer["tick_ms"]) > 0.0, optimizer
    assert int(optimizer["keyframes"]) == client.next_k, optimizer
    # odometry again: OK again
    client.wait_status(node, "odometry", OK, "OK when the odometry comes back",
                       while_waiting=lambda: client.publish_odometry(1))
    node.assert_alive()


def test_pause_counts_inputs_keeps_the_graph_and_resume_adds_again(client: Client,
                                                                   node: NodeProcess) -> None:
    taken = client.next_k
    before = client.wait_stats(node, lambda s: s["odometry_accepted"] == taken,
                               f"{taken} odometry messages accepted")
    path = client.latest_path(node, lambda m: len(m.poses) == taken, f"a path of {taken}")
    response = client.call("pause", node)
    assert response.success and response.message.startswith("paused:"), response.message
    assert client.call("pause", node).message.startswith("already paused"), "idempotent"
    paused = client.wait_status(node, "optimizer", WARN, "the optimizer status paused")
    assert paused["optimizer"].message.startswith("paused for "), paused["optimizer"].message
    assert values(paused["odometry"])["paused"] == "true"
    # 60 messages (6 s, 6 m) and a loop closure to the start while paused: counted only
    client.publish_odometry(60)
    closure = msg_adapters.make_pose_with_covariance_stamped(
        TYPES, T0_NS + (client.next_k - 1) * DT_NS, f"{T0_NS / 1e9:.9f}",
        [STEP_M * (client.next_k - 1), 0, 0, 0, 0, 0, 1], COVARIANCE)
    client.closures.publish(closure)
    during = client.wait_stats(
        node, lambda s: s["odometry_paused"] == 60 and s["closures_paused"] == 1,
        "60 odometry messages and one closure counted while paused")
    for name in ("odometry_received", "odometry_accepted", "keyframes", "edges",
                 "closures_received", "closures_accepted", "odometry_stamp_gaps"):
        assert during[name] == before[name], (name, before[name], during[name])
    assert during["paused"] is True and during["service_calls_pause"] == 2
    assert values(client.wait_status(node, "odometry", WARN, "paused odometry counted")[
        "odometry"])["paused_messages"] == "60"
    unchanged = client.latest_path(node, lambda m: True, "the latched path while paused")
    assert [p.pose.position.x for p in unchanged.poses] == [p.pose.position.x
                                                           for p in path.poses]
    # resume: the next messages are added, chained to the last one taken
    response = client.call("resume", node)
    assert response.success, response.message
    assert "60 odometry and 1 loop closure message(s)" in response.message, response.message
    assert client.call("resume", node).message.startswith("not paused"), "idempotent"
    client.publish_odometry(20)
    after = client.wait_stats(node, lambda s: s["odometry_accepted"] == taken + 20,
                              "the odometry after ~/resume accepted")
    assert after["keyframes"] == taken + 20 and after["paused"] is False, after
    assert after.get("odometry_segments", 0) == 0, "no new segment across the pause"
    assert after.get("odometry_held", 0) == 0, "the step across the pause is not held"
    assert after["odometry_stamp_gaps"] == before["odometry_stamp_gaps"], "not a loss"
    assert after["odometry_paused"] == 60 and after["closures_paused"] == 1
    resumed = client.latest_path(node, lambda m: len(m.poses) == taken + 20,
                                 "the path grown after ~/resume")
    last_x = resumed.poses[-1].pose.position.x
    assert abs(last_x - STEP_M * (client.next_k - 1)) < 1e-6, last_x
    client.wait_status(node, "optimizer", OK, "the optimizer status OK after ~/resume")
    assert "Traceback" not in node.output()


def test_pause_and_resume_are_logged(node: NodeProcess) -> None:
    out = node.output()
    assert "~/pause called (caller unknown" in out and "~/resume called (caller unknown" in out
    assert "~/resume: resumed after " in out
    assert Path(node.log).exists()
