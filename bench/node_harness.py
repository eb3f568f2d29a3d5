"""Shared harness of the benchmarks that drive the ROS node (``bench_load``, ``bench_node_intake``).

* :func:`isolate_ros`: own ROS domain, localhost-only discovery, a log dir if none;
* :func:`start_node` / :func:`stop_node`: the node (``python -m graph_slam_backend.node``,
  the code ``ros2 run graph_slam_backend node`` runs) as a child process of the repository;
* :class:`BenchClient`: the bench's rclpy node: input publishers, ``std_srvs/Trigger``
  calls and ``~/stats``, waiting with deadlines, spun in the calling thread or in a thread
  of its own;
* :func:`paced`: message indices at a target rate; :func:`settle`: wait until the node has
  counted what was sent.

The bench scripts run as ``python bench/<script>.py``, so this folder is on ``sys.path``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
NODE = "/graph_slam_backend"


def isolate_ros(log_prefix: str) -> dict[str, str]:
    """Own ROS domain (unless one is set), localhost discovery, a log dir: set in os.environ.

    ``GSB_BENCH_DOMAIN_ID`` chooses the domain; without ``ROS_LOG_DIR`` and ``HOME`` the ROS
    logs go to a new temporary folder named ``<log_prefix>...``.
    """
    values = {
        "ROS_DOMAIN_ID": os.environ.get("GSB_BENCH_DOMAIN_ID", str(102 + os.getpid() % 100)),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"),
    }
    if "ROS_LOG_DIR" not in os.environ and "HOME" not in os.environ:
        values["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix=log_prefix)
    os.environ.update(values)
    return values


def start_node(params: list[str], log_path: Path) -> subprocess.Popen:
    """``python -m graph_slam_backend.node --ros-args -p <param>...``, output in ``log_path``."""
    cmd = [sys.executable, "-m", "graph_slam_backend.node", "--ros-args"]
    for p in params:
        cmd += ["-p", p]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p
    )
    with log_path.open("w") as log:
        return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, cwd=REPO_ROOT)


def stop_node(process: subprocess.Popen, timeout: float) -> None:
    """SIGINT (a clean shutdown); SIGKILL if the node is still running after ``timeout``."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5.0)


class BenchClient:
    """The bench's rclpy node: input publishers and ``std_srvs/Trigger`` clients.

    ``threaded``: an executor thread spins the node, so that several threads may call
    services (waits sleep); otherwise the waits spin the executor themselves.
    """

    def __init__(self, process: subprocess.Popen, name: str, threaded: bool = False) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_srvs.srv import Trigger

        self.rclpy = rclpy
        self.trigger = Trigger
        self.process = process
        rclpy.init()
        self.node = rclpy.create_node(name)
        #: The node's input QoS.
        self.input_qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1000,
            reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
        )
        self.clients: dict[str, Any] = {}
        self._client("stats")  # before an executor thread spins the node
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._spinner: threading.Thread | None = None
        if threaded:
            self._spinner = threading.Thread(target=self._spin, name="executor", daemon=True)
            self._spinner.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # shut down
            pass

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        self.rclpy.try_shutdown()

    def input_publisher(self, topic: str) -> Any:
        """A ``geometry_msgs/PoseWithCovarianceStamped`` publisher with the input QoS."""
        from geometry_msgs.msg import PoseWithCovarianceStamped

        return self.node.create_publisher(PoseWithCovarianceStamped, topic, self.input_qos)

    def wait_until(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.process.poll() is not None:
                raise RuntimeError(f"the node exited (code {self.process.returncode})")
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out after {timeout} s waiting for {what}")
            if self._spinner is None:
                self.executor.spin_once(timeout_sec=0.05)
            else:
                time.sleep(0.02)

    def wait_subscribed(self, *publishers: Any, timeout: float = 30.0) -> None:
        """Until the node subscribes to every publisher's topic."""
        topics = " and ".join(p.topic_name.lstrip("/") for p in publishers)
        self.wait_until(lambda: all(p.get_subscription_count() >= 1 for p in publishers),
                        timeout, f"the node to subscribe to {topics}")

    def _client(self, service: str) -> Any:
        if service not in self.clients:
            self.clients[service] = self.node.create_client(self.trigger, f"{NODE}/{service}")
        return self.clients[service]

    def call(self, service: str, timeout: float = 30.0) -> Any:
        """Call ``~/<service>`` of the node; the response, or RuntimeError unless success."""
        client = self._client(service)
        self.wait_until(client.service_is_ready, 30.0, f"the ~/{service} service")
        future = client.call_async(self.trigger.Request())
        self.wait_until(future.done, timeout, f"the ~/{service} response")
        response = future.result()
        if response is None or not response.success:
            raise RuntimeError(f"~/{service} failed: {response}")
        return response

    def stats(self, timeout: float = 30.0) -> dict[str, Any]:
        return json.loads(self.call("stats", timeout).message)

    def settle(self, before: dict[str, Any], sent: int, timeout: float, still_s: float,
               poll_s: float) -> tuple[dict[str, Any], int]:
        """Poll ``~/stats`` until the node has run ``sent`` more odometry callbacks than in
        ``before``, the count stops moving for ``still_s``, or ``timeout``.

        Returns the last stats and the callbacks since ``before``.
        """
        deadline, last_seen, still_since = time.monotonic() + timeout, -1, time.monotonic()
        while True:
            after = self.stats()
            received = after.get("odometry_messages", 0) - before.get("odometry_messages", 0)
            if received >= sent or time.monotonic() > deadline:
                return after, received
            if received != last_seen:
                last_seen, still_since = received, time.monotonic()
            elif time.monotonic() - still_since > still_s:
                return after, received
            time.sleep(poll_s)


def paced(count: int, rate: float, start: float, spin: bool = False) -> Iterator[int]:
    """``0 .. count - 1``, index ``k`` once ``time.perf_counter()`` reaches
    ``start + k / rate``.

    ``spin``: busy-wait for each index (exact spacing, costs a core); otherwise sleep in
    1 ms ticks, yielding the indices that are due at each tick (the mean rate is the same).
    """
    period = 1.0 / rate
    perf = time.perf_counter
    for k in range(count):
        target = start + k * period
        if spin:
            while perf() < target:
                pass
        else:
            ahead = target - perf()
            if ahead > 0.0:
                time.sleep(max(ahead, 0.001))
        yield k
