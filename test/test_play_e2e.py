"""End to end over DDS: ``play`` a bag (with /clock) into the live node, compare with replay.

* ``play`` alone: every message arrives byte-identical, ``/clock`` follows the bag time.
* ``play --clock`` -> the node (own process, ``use_sim_time:=true``, the bag's matching
  parameters); after play ended the test calls the node's ``~/optimize`` (std_srvs/Trigger)
  once, and the node's next ``optimized_path`` equals the offline replay's final path.

Both executables are started exactly as ``ros2 run graph_slam_backend <exe>`` would.
"""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from ros_harness import start_node
from simulated_bags import manhattan_bag

from graph_slam_backend.bags.bag_io import BagReader
from graph_slam_backend.bags.replay.replay import replay

NODE_MODULE = Path(__file__).resolve().parents[1] / "graph_slam_backend" / "node.py"


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    made = manhattan_bag(tmp_path_factory.mktemp("e2e"), 40, seed=6, rate_hz=10.0,
                         closure_delay_s=0.3)
    assert made.closure_messages > 0
    return made


@contextmanager
def spinning(node) -> Iterator[None]:
    """Spin ``node`` in a background thread."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield
    finally:
        executor.shutdown(timeout_sec=2.0)
        thread.join(timeout=5.0)


class Received:
    """Messages kept by subscription callbacks (on the executor's thread), read from the test.

    ``keep(name)`` is the callback that appends to list ``name``; ``messages(name)`` is a copy
    of it; ``wait_for(name, count, timeout)`` polls until it holds ``count`` messages (or the
    timeout passes) and tells whether it does.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lists: dict[str, list] = defaultdict(list)

    def keep(self, name: str):  # noqa: ANN201 - an rclpy callback
        def callback(msg) -> None:  # noqa: ANN001
            with self._lock:
                self._lists[name].append(msg)
        return callback

    def messages(self, name: str) -> list:
        with self._lock:
            return list(self._lists[name])

    def wait_for(self, name: str, count: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while len(self.messages(name)) < count and time.monotonic() < deadline:
            time.sleep(0.05)
        return len(self.messages(name)) >= count


@pytest.fixture()
def rclpy_context():
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        context.try_shutdown()


def _run(cmd: list[str], env: dict, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


def test_play_publishes_the_bag(small_bag, installed_prefix, rclpy_context):
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    node = rclpy.create_node("play_listener", context=rclpy_context)
    received = Received()
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(PoseWithCovarianceStamped, "odometry", received.keep("odometry"),
                             qos, raw=True)
    node.create_subscription(PoseWithCovarianceStamped, "loop_closure",
                             received.keep("loop_closure"), qos, raw=True)
    node.create_subscription(Clock, "/clock", received.keep("clock"), QoSProfile(depth=1000))
    with spinning(node):
        done = _run([str(installed_prefix.ros2_run("play")), str(small_bag.path), "--clock",
                     "100", "--rate", "16", "--topics", "odometry", "loop_closure"],
                    installed_prefix.env, timeout=120)
        received.wait_for("odometry", small_bag.odometry_messages, timeout=5.0)
        time.sleep(0.2)
    node.destroy_node()
    assert done.returncode == 0, done.stderr
    with BagReader(small_bag.path) as bag:
        expected = {t: [bytes(m.data) for m in bag.messages([t])]
                    for t in ("odometry", "loop_closure")}
        last_log = max(m.log_time_ns for m in bag.messages(["odometry", "loop_closure"]))
    assert [bytes(m) for m in received.messages("odometry")] == expected["odometry"]
    assert [bytes(m) for m in received.messages("loop_closure")] == expected["loop_closure"]
    clocks = [c.clock.sec * 10**9 + c.clock.nanosec for c in received.messages("clock")]
    assert len(clocks) > small_bag.odometry_messages  # per message plus the 100 Hz ticks
    assert all(a <= b for a, b in zip(clocks, clocks[1:], strict=False))
    assert clocks[-1] == last_log


def test_play_publishes_nav_msgs_odometry_as_recorded(installed_prefix, rclpy_context,
                                                     tmp_path):
    """A ``nav_msgs/Odometry`` odometry topic is played with its type and bytes."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from graph_slam_backend.bags.bag_io import BagWriter, jazzy_typestore
    from msg_adapters import RosbagsTypes, make_odometry

    types = RosbagsTypes(jazzy_typestore())
    with BagWriter(tmp_path / "odom_bag") as writer:
        writer.add_topic("odometry", "nav_msgs/msg/Odometry")
        for k in range(25):
            t = 2_000_000_000 + k * 20_000_000
            writer.write("odometry", t, make_odometry(types, t, "odom", "base_link",
                                                      [0.1 * k, 0, 0, 0, 0, 0, 1], np.eye(6)))
    node = rclpy.create_node("play_odometry_listener", context=rclpy_context)
    received = Received()
    node.create_subscription(Odometry, "odometry", received.keep("odometry"), QoSProfile(
        depth=1000, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    with spinning(node):
        done = _run([str(installed_prefix.ros2_run("play")), str(tmp_path / "odom_bag"),
                     "--rate", "4"], installed_prefix.env, timeout=120)
        received.wait_for("odometry", 25, timeout=5.0)
    node.destroy_node()
    assert done.returncode == 0, done.stderr
    with BagReader(tmp_path / "odom_bag") as bag:
        expected = [bytes(m.data) for m in bag.messages(["odometry"])]
    assert [bytes(m) for m in received.messages("odometry")] == expected


@pytest.mark.skipif(not NODE_MODULE.is_file(),
                    reason="graph_slam_backend/node.py (the live node) is not written yet")
def test_node_over_dds_equals_replay(small_bag, installed_prefix, rclpy_context, tmp_path):
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_srvs.srv import Trigger

    params = small_bag.write_parameters(tmp_path / "params.yaml", optimization_period=5.0)
    expected = replay(small_bag.path, small_bag.backend_config(optimization_period=5.0))
    exp_stamps, exp_poses = expected.final_path

    env = installed_prefix.env
    node_proc = start_node(installed_prefix, tmp_path / "node.log", ["use_sim_time:=true"],
                           ["--params-file", str(params)])
    node = rclpy.create_node("e2e_checker", context=rclpy_context)
    received = Received()
    node.create_subscription(PathMsg, "optimized_path", received.keep("path"), QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    try:
        with spinning(node):
            service = _find_optimize_service(node, timeout=30.0)
            assert service, "the node offers no ~/optimize (std_srvs/srv/Trigger) service"
            done = _run([str(installed_prefix.ros2_run("play")), str(small_bag.path),
                         "--clock", "--rate", "10", "--topics", "odometry", "loop_closure",
                         "--wait-for-subscribers", "30"], env, timeout=180)
            assert done.returncode == 0, done.stderr
            assert "no subscriber" not in done.stderr, done.stderr
            client = node.create_client(Trigger, service)
            assert client.wait_for_service(timeout_sec=10.0)
            before = len(received.messages("path"))
            response = client.call_async(Trigger.Request())
            deadline = time.monotonic() + 60.0
            while not response.done() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert response.done() and response.result().success, response.result()
            received.wait_for("path", before + 1, timeout=deadline - time.monotonic())
            time.sleep(0.5)
            paths = received.messages("path")
            final = paths[-1] if len(paths) > before else None
    finally:
        node.destroy_node()
        node_proc.stop(signal.SIGINT, timeout=15.0, strict=False)
    assert final is not None, (
        f"no optimized_path after ~/optimize; node output:\n{node_proc.output()}"
    )
    stamps = np.array([p.header.stamp.sec * 10**9 + p.header.stamp.nanosec
                       for p in final.poses])
    poses = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z,
                       p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z,
                       p.pose.orientation.w] for p in final.poses])
    assert final.header.frame_id == "map"
    assert np.array_equal(stamps, exp_stamps)
    same_sign = np.where((poses[:, 3:] * exp_poses[:, 3:]).sum(1, keepdims=True) < 0, -1.0, 1.0)
    poses[:, 3:] *= same_sign
    difference = np.abs(poses - exp_poses).max()
    print(f"node vs replay: max pose difference {difference:.3g}")
    assert difference < 1e-6


def _find_optimize_service(node, timeout: float) -> str | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for name, types in node.get_service_names_and_types():
            if name.endswith("/optimize") and "std_srvs/srv/Trigger" in types:
                return name
        time.sleep(0.2)
    return None
