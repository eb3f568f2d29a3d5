"""End-to-end tests of the rclpy node over real DDS (no mocks).

The node runs as a separate process started exactly as ``ros2 run graph_slam_backend
node`` would (``installed_prefix.ros2_run("node")``); this process talks to it through an
rclpy node of its own.  One 2D node process is shared by the module (the tests build on
each other in file order); the 3D test starts its own.

The traffic is generated from a known simulated graph
(:func:`graph_slam_backend.eval.simulation.simulate`): the odometry is the composed
measurements, as a front-end accumulates them, and every message is a keyframe
(``keyframe_distance = keyframe_angle = 0``), so the node's graph is the simulated graph
and its optimum must match a batch :func:`graph_slam_backend.solver.optimizer.optimize` of it.
"""

from __future__ import annotations

import signal
import subprocess
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import ros_harness  # noqa: E402
from nav_msgs.msg import Path as PathMsg  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from ros_harness import LATCHED_QOS, NODE, NodeProcess, ros_client  # noqa: E402

import msg_adapters  # noqa: E402
from graph_slam_backend.eval.simulation import SimulationConfig, simulate  # noqa: E402
from graph_slam_backend.geometry import se2  # noqa: E402
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph  # noqa: E402
from graph_slam_backend.io.g2o import read_g2o  # noqa: E402
from graph_slam_backend.noise.propagation import body_to_parent_covariance  # noqa: E402
from graph_slam_backend.solver.optimizer import SolverConfig, optimize  # noqa: E402

T0_NS = 1_000_000_000_000  # first stamp: 1000 s
DT_NS = 100_000_000  # 0.1 s between odometry messages
DISCOVERY_S = 15.0
TOLERANCE = 1e-6

TYPES = msg_adapters.RclpyTypes()


# ------------------------------------------------------------------------------ helpers
def start_node(installed_prefix: Any, base: Path, mode: str, *extra: str,
               graph_file: Path | None = None) -> NodeProcess:
    """Start ``ros2 run graph_slam_backend node --ros-args -p ...`` with outputs in ``base``.

    Every odometry message is a keyframe; the timer optimizes every 0.2 s.  ``extra``:
    more ``name:=value`` parameters.
    """
    graph_file = graph_file or base / "graph.g2o"
    params = [
        f"mode:={mode}", "keyframe_distance:=0.0", "keyframe_angle:=0.0",
        "optimization_period:=0.2", "max_iterations:=100", f"graph_file:={graph_file}",
        # plain least squares, as the batch reference (no robust kernel, no gate)
        "loop_closure_kernel:=none", "loop_closure_max_error:=0.0",
        # a closure may overtake its odometry (other topic): let it wait in the queue
        "closure_future_seconds:=1000.0",
        # the traffic is a simulated graph, one message per pose: 90-degree turns within
        # 0.1 s, which the odometry fault checks would take for teleports
        "max_linear_speed:=.inf", "max_angular_speed:=.inf", "max_step_mahalanobis:=.inf",
        *extra,
    ]
    node = ros_harness.start_node(installed_prefix, base / "node.log", params)
    node.graph_file = graph_file
    return node


@dataclass
class Client(ros_harness.Client):
    """The harness client, keeping the latest ``optimized_path`` messages."""

    paths: deque[Any] = field(default_factory=lambda: deque(maxlen=10))  # latest Paths


@pytest.fixture(scope="module")
def client(ros_env: dict[str, str]) -> Iterator[Client]:
    with ros_client("test_node_client", Client, discovery_s=DISCOVERY_S) as c:
        c.node.create_subscription(PathMsg, "optimized_path", lambda msg: c.paths.append(msg),
                                   LATCHED_QOS)
        yield c


@pytest.fixture(scope="module")
def node_2d(
    installed_prefix: Any, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[NodeProcess]:
    proc = start_node(installed_prefix, tmp_path_factory.mktemp("node_2d"), "2d")
    try:
        yield proc
    finally:
        proc.kill()


# ------------------------------------------------------------------------ traffic
@dataclass
class Traffic:
    """Messages derived from a simulated graph, and the batch optimum to expect."""

    graph: PoseGraph
    stamps: np.ndarray  # (N,) int ns, one per pose
    odometry: list[Any]
    closures: list[Any]
    expected: np.ndarray  # batch optimum, internal poses (N, 3|7)


def _pose7(pose: np.ndarray, dim: int) -> np.ndarray:
    return msg_adapters.pose2d_to_pose7(pose) if dim == 2 else np.asarray(pose, dtype=float)


def _ros_covariance(information: np.ndarray, dim: int) -> np.ndarray:
    """ROS 6x6 body-frame covariance whose information (as the node computes it) is given.

    2D: the (x, y, yaw) block is the inverse information at rows/cols (0, 1, 5).  3D: the
    g2o EDGE_SE3:QUAT information is over the quaternion vector part, half the rotation
    vector, so Cov_ros = J^-1 inv(info) J^-1 with J = diag(1, 1, 1, 1/2, 1/2, 1/2)
    (see graph_slam_backend.noise.information).
    """
    cov = np.linalg.inv(information)
    if dim == 3:
        j_inv = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
        return cov * j_inv[:, None] * j_inv[None, :]
    out = np.diag([0.0, 0.0, 1e6, 1e6, 1e6, 0.0])
    idx = np.array([0, 1, 5])
    out[idx[:, None], idx[None, :]] = cov
    return out


def make_traffic(config: SimulationConfig) -> Traffic:
    sim = simulate(config)
    g = sim.graph
    dim = g.dim
    n = g.num_poses
    stamps = T0_NS + DT_NS * np.arange(n, dtype=np.int64)
    # odometry = composed measurements (exactly the simulated graph's initial poses)
    odo = np.flatnonzero(g.edge_kind == EdgeKind.ODOMETRY)
    assert np.array_equal(g.edge_i[odo], np.arange(n - 1)), "odometry edges must chain"
    covs = [_ros_covariance(g.information[odo[0]], dim)]
    covs += [_ros_covariance(g.information[e], dim) for e in odo]
    odometry = [
        msg_adapters.make_pose_with_covariance_stamped(
            TYPES, int(stamps[k]), "odom", _pose7(g.poses[k], dim), covs[k]
        )
        for k in range(n)
    ]
    closures = []
    for e in np.flatnonzero(g.edge_kind == EdgeKind.LOOP_CLOSURE):
        i, j, z = int(g.edge_i[e]), int(g.edge_j[e]), g.measurements[e]
        body = _ros_covariance(g.information[e], dim)
        # the message covariance is along the axes of the robot frame at t_i
        block = body if dim == 3 else body[np.ix_([0, 1, 5], [0, 1, 5])]
        parent = body_to_parent_covariance(block, z, dim)
        if dim == 2:
            body[np.ix_([0, 1, 5], [0, 1, 5])] = parent
            parent = body
        msg = msg_adapters.make_pose_with_covariance_stamped(
            TYPES, int(stamps[j]), msg_adapters.format_frame_id_stamp(int(stamps[i])),
            _pose7(z, dim), parent,
        )
        closures.append((j, msg))
    batch = g.copy()
    batch.set_fixed([0], True)
    result = optimize(batch, SolverConfig(initialization="none", max_iterations=100))
    assert result.status == "converged", result.message
    return Traffic(g, stamps, odometry, [m for _, m in sorted(closures, key=lambda c: c[0])],
                   result.poses)


def send(client: Client, node: NodeProcess, traffic: Traffic) -> None:
    """Publish the odometry, each closure right after its newer pose, and flush."""
    odom_pub, loop_pub = client.publishers()
    client.wait_matched(odom_pub, node)
    client.wait_matched(loop_pub, node)
    closures_at: dict[int, list[Any]] = {}
    for msg in traffic.closures:
        k = int((msg_adapters.stamp_to_ns(msg.header.stamp) - T0_NS) // DT_NS)
        closures_at.setdefault(k, []).append(msg)
    for k, msg in enumerate(traffic.odometry):
        odom_pub.publish(msg)
        for closure in closures_at.get(k, []):
            loop_pub.publish(closure)
    client.flush(odom_pub)
    client.flush(loop_pub)
    client.node.destroy_publisher(odom_pub)
    client.node.destroy_publisher(loop_pub)


def path_poses(msg: Any, dim: int) -> tuple[np.ndarray, np.ndarray]:
    stamps, poses7 = msg_adapters.path_to_arrays(msg)
    return stamps, (msg_adapters.pose7_to_pose2d(poses7) if dim == 2 else poses7)


def pose_error(a: np.ndarray, b: np.ndarray, dim: int) -> float:
    """Largest translation / rotation difference between two pose arrays."""
    if dim == 2:
        return float(max(np.abs(a[:, :2] - b[:, :2]).max(),
                         np.abs(se2.wrap_angle(a[:, 2] - b[:, 2])).max()))
    # q and -q are the same rotation
    dq = np.minimum(np.abs(a[:, 3:] - b[:, 3:]).max(axis=1),
                    np.abs(a[:, 3:] + b[:, 3:]).max(axis=1))
    return float(max(np.abs(a[:, :3] - b[:, :3]).max(), dq.max()))


def optimize_and_check(client: Client, node: NodeProcess, traffic: Traffic) -> Any:
    """Wait for the node to take all traffic, call ~/optimize, check the Path to 1e-6."""
    n, dim = traffic.graph.num_poses, traffic.graph.dim
    loops = len(traffic.closures)
    client.wait_stats(
        node, lambda s: s["odometry_accepted"] == n and s["closures_accepted"] == loops,
        f"{n} odometry messages and {loops} closures accepted",
    )
    response = client.call("optimize", node)
    assert response.success, response.message
    assert f"{n} keyframes" in response.message, response.message
    best = [np.inf]

    def matches() -> bool:
        if not client.paths or len(client.paths[-1].poses) != n:
            return False
        stamps, poses = path_poses(client.paths[-1], dim)
        best[0] = pose_error(poses, traffic.expected, dim)
        return bool(np.array_equal(stamps, traffic.stamps)) and best[0] < TOLERANCE

    client.spin_until(matches, 15.0, f"an optimized_path matching the batch optimum "
                      f"(best error so far {best[0]:.3g}; last ~/optimize: {response.message})",
                      node)
    assert client.paths[-1].header.frame_id == "map"
    return client.paths[-1]


# --------------------------------------------------------------------------- tests 2D
TRAFFIC_2D = SimulationConfig(scenario="manhattan", num_poses=150, seed=3)


@pytest.fixture(scope="module")
def traffic_2d() -> Traffic:
    t = make_traffic(TRAFFIC_2D)
    assert len(t.closures) >= 5, "the simulated walk should revisit places"
    return t


def test_optimized_path_matches_batch_2d(client: Client, node_2d: NodeProcess,
                                         traffic_2d: Traffic) -> None:
    send(client, node_2d, traffic_2d)
    optimize_and_check(client, node_2d, traffic_2d)


def test_late_subscriber_gets_last_path(client: Client, node_2d: NodeProcess,
                                        traffic_2d: Traffic) -> None:
    path = client.latest_path(node_2d, lambda m: True, "the latched Path")
    _, poses = path_poses(path, 2)
    assert poses.shape[0] == traffic_2d.graph.num_poses
    assert pose_error(poses, traffic_2d.expected, 2) < TOLERANCE


def test_save_graph_writes_readable_g2o(client: Client, node_2d: NodeProcess,
                                        traffic_2d: Traffic) -> None:
    response = client.call("save_graph", node_2d)
    assert response.success, response.message
    assert str(node_2d.graph_file) in response.message, response.message
    g = read_g2o(node_2d.graph_file)
    assert g.num_poses == traffic_2d.graph.num_poses
    assert g.num_edges == traffic_2d.graph.num_edges
    assert pose_error(g.poses, traffic_2d.expected, 2) < TOLERANCE


def test_invalid_parameter_change_refused(client: Client, node_2d: NodeProcess) -> None:
    params = AsyncParameterClient(client.node, NODE)
    client.spin_until(lambda: params.services_are_ready(), DISCOVERY_S,
                      "the parameter services", node_2d)
    future = params.set_parameters([Parameter("keyframe_distance", value=-1.0)])
    client.spin_until(future.done, 10.0, "set_parameters", node_2d)
    result = future.result().results[0]
    assert not result.successful
    assert "keyframe_distance" in result.reason and "-1" in result.reason, result.reason


def test_malformed_messages_do_not_crash(client: Client, node_2d: NodeProcess,
                                         traffic_2d: Traffic) -> None:
    n = traffic_2d.graph.num_poses
    t_next = T0_NS + DT_NS * n
    odom_pub, loop_pub = client.publishers()
    client.wait_matched(odom_pub, node_2d)
    client.wait_matched(loop_pub, node_2d)
    bad_closure = msg_adapters.make_pose_with_covariance_stamped(
        TYPES, t_next, "abc", (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), np.eye(6) * 0.01
    )
    loop_pub.publish(bad_closure)
    bad_odom = msg_adapters.make_pose_with_covariance_stamped(
        TYPES, t_next, "odom", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), np.eye(6) * 0.01
    )
    bad_odom.pose.pose.orientation.w = 0.0  # zero quaternion
    odom_pub.publish(bad_odom)
    nan_odom = msg_adapters.make_pose_with_covariance_stamped(
        TYPES, t_next, "odom", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), np.eye(6) * 0.01
    )
    nan_odom.pose.pose.position.x = float("nan")
    odom_pub.publish(nan_odom)
    wrong_frame = msg_adapters.make_pose_with_covariance_stamped(
        TYPES, t_next, "world", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), np.eye(6) * 0.01
    )
    odom_pub.publish(wrong_frame)
    client.flush(odom_pub)
    client.flush(loop_pub)
    stats = client.wait_stats(
        node_2d,
        lambda s: s.get("closures_rejected_bad_frame_id_stamp", 0) == 1
        and s.get("odometry_messages", 0) == n + 3,
        "the malformed messages to be counted",
    )
    # one set of counter names with replay's summary.json: rejected messages are counted by
    # the back-end (odometry_received / closures_received account for every message)
    assert stats.get("odometry_rejected_invalid_pose") == 2, stats  # zero quaternion, NaN
    assert stats["odometry_received"] == stats["odometry_messages"] == n + 3, stats
    assert stats.get("odometry_rejected_bad_frame") == 1, stats
    assert stats["keyframes"] == n and stats["odometry_accepted"] == n, stats
    run_ms = stats["optimization_run_ms"]  # the wall times of the node's optimizations
    assert run_ms["count"] >= 1 and run_ms["total_ms"] >= run_ms["max_ms"] > 0.0, stats
    node_2d.assert_alive()
    assert "Traceback" not in node_2d.output()

    # valid traffic still works: one more keyframe and a closure from it to pose 0
    last = traffic_2d.graph.poses[-1]
    step = np.array([0.5, 0.0, 0.0])
    odom_pub.publish(msg_adapters.make_pose_with_covariance_stamped(
        TYPES, t_next, "odom", _pose7(se2.compose(last, step), 2), np.eye(6) * 1e-4
    ))
    rel = se2.between(traffic_2d.expected[0], se2.compose(traffic_2d.expected[-1], step))
    loop_pub.publish(msg_adapters.make_pose_with_covariance_stamped(
        TYPES, t_next, msg_adapters.format_frame_id_stamp(T0_NS), _pose7(rel, 2),
        np.eye(6) * 1e-2,
    ))
    client.flush(odom_pub)
    client.flush(loop_pub)
    loops = len(traffic_2d.closures)
    client.wait_stats(node_2d, lambda s: s["keyframes"] == n + 1
                      and s["closures_accepted"] == loops + 1, "the valid traffic")
    response = client.call("optimize", node_2d)
    assert response.success and f"{n + 1} keyframes" in response.message, response.message
    client.spin_until(lambda: len(client.paths[-1].poses) == n + 1, 10.0,
                      f"a Path with {n + 1} poses", node_2d)
    client.node.destroy_publisher(odom_pub)
    client.node.destroy_publisher(loop_pub)


def test_reset_empties_path(client: Client, node_2d: NodeProcess) -> None:
    response = client.call("reset", node_2d)
    assert response.success, response.message
    client.spin_until(lambda: len(client.paths[-1].poses) == 0, 10.0, "an empty Path", node_2d)
    stats = client.stats(node_2d)
    assert stats["keyframes"] == 0 and stats["edges"] == 0, stats


def test_clean_shutdown_on_sigint(node_2d: NodeProcess) -> None:
    node_2d.assert_alive()
    code = node_2d.stop(signal.SIGINT)
    output = node_2d.output()
    assert code == 0, f"exit code {code}:\n{node_2d.tail()}"
    assert "Traceback" not in output, output


def test_resume_from_saved_graph(client: Client, installed_prefix: Any, tmp_path: Path,
                                 node_2d: NodeProcess, traffic_2d: Traffic) -> None:
    """A node started with the saved graph_file resumes from it (after node_2d stopped)."""
    assert node_2d.process.poll() is not None, "runs after test_clean_shutdown_on_sigint"
    client.paths.clear()
    proc = start_node(installed_prefix, tmp_path, "2d", graph_file=node_2d.graph_file)
    try:
        n = traffic_2d.graph.num_poses
        client.spin_until(lambda: bool(client.paths) and len(client.paths[-1].poses) == n,
                          DISCOVERY_S, f"the resumed Path with {n} poses", proc)
        _, poses = path_poses(client.paths[-1], 2)
        assert pose_error(poses, traffic_2d.expected, 2) < TOLERANCE
        stats = client.stats(proc)
        assert stats["keyframes"] == n and stats["edges"] == traffic_2d.graph.num_edges, stats
        assert "resumed from" in proc.output()
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.tail()


def test_invalid_parameter_at_startup(installed_prefix: Any, tmp_path: Path) -> None:
    cmd = [str(installed_prefix.ros2_run("node")), "--ros-args", "-p", "mode:=4d"]
    result = subprocess.run(cmd, env=installed_prefix.env, capture_output=True, text=True,
                            timeout=60, stdin=subprocess.DEVNULL)
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert "mode" in output and "4d" in output, output
    assert "Traceback" not in output, output


# --------------------------------------------------------------------------- test 3D
def test_optimized_path_matches_batch_3d(client: Client, installed_prefix: Any,
                                         tmp_path: Path) -> None:
    traffic = make_traffic(SimulationConfig(scenario="helix", num_poses=100, seed=5))
    assert len(traffic.closures) >= 5
    # use_sim_time without a /clock: stamps come from the messages, timers run on the
    # steady clock, so the node works the same
    proc = start_node(installed_prefix, tmp_path, "3d", "use_sim_time:=true")
    try:
        client.paths.clear()
        send(client, proc, traffic)
        optimize_and_check(client, proc, traffic)
        code = proc.stop(signal.SIGTERM)
        assert code == 0, f"exit code {code} after SIGTERM:\n{proc.tail()}"
    finally:
        proc.kill()
