"""ROS 2 node around the graph SLAM back-end (``ros2 run graph_slam_backend node``).

Glue only: subscriptions, publishers, services, parameters.  What a message, a rejected
message or a timer tick triggers (outputs, coalescing, optimization cadence, counters) is
decided by :class:`~graph_slam_backend.backend.session.Session`, which bag replay uses too;
keyframes, loop closures and covariances by its
:class:`~graph_slam_backend.backend.facade.Backend`.  Messages are read by
:mod:`graph_slam_backend.ros.intake`, outputs built by :mod:`graph_slam_backend.ros.outputs`,
the solver runs on :mod:`graph_slam_backend.ros.worker`'s thread, :func:`main` is in
:mod:`graph_slam_backend.ros.main`.

Interface (node name ``graph_slam_backend``; all names relative, so remappable)
---------------------------------------------------------------------------------
Subscriptions (types, QoS, drains, QoS and type warnings and lost-message counting in
:mod:`graph_slam_backend.ros.inputs`, :mod:`graph_slam_backend.ros.topic_check` and
:mod:`graph_slam_backend.ros.input_health`):

* ``odometry`` (``PoseWithCovarianceStamped`` or ``nav_msgs/Odometry``, see
  ``odometry_message_type``; best effort, keep last 10000): pose of ``base_frame`` in
  ``odom_frame`` at ``header.stamp``.  Lost messages are counted (``~/stats``, a throttled
  warning), and a silence longer than ``odometry_timeout`` is warned about.
* ``loop_closure`` (``PoseWithCovarianceStamped``; reliable, keep all: none is ever
  overwritten): pose of the robot at ``header.stamp`` (``t_j``) in the robot frame at
  ``t_i``; ``header.frame_id`` holds ``t_i`` as seconds with nine decimals.

Publications (all in ``map_frame``):

* ``optimized_path`` (``nav_msgs/Path``; reliable, transient local, depth 1): keyframe
  poses, after every optimization and on new keyframes.
* ``corrected_pose`` (``PoseWithCovarianceStamped``): one per odometry message (at most
  ``corrected_pose_max_rate``), in the map with the marginal covariance of its keyframe
  carried forward.
* ``map_to_odom`` (``geometry_msgs/TransformStamped``; transient local, depth 1), every
  ``tf_publish_period`` and on changes, also broadcast on ``/tf`` when ``tf2_ros`` is
  importable and ``publish_tf`` is true.
* ``graph_markers`` (``visualization_msgs/MarkerArray``; transient local, depth 1).

Services (``std_srvs/Trigger``): ``~/optimize`` (responds after the run, with the
summary), ``~/reset``, ``~/save_graph`` (g2o + resume data at ``graph_file``),
``~/stats`` (:meth:`Session.stats` and intake timing, as JSON in ``message``).

Threads
-------
One :class:`~rclpy.executors.SingleThreadedExecutor` runs every ROS callback, in order, so
odometry is never reordered; each input callback also takes the messages already queued
on its subscription (``take_message``, up to :data:`ODOMETRY_DRAIN_BATCH`), which raised
the intake from 2-5 kHz to about 20 kHz on 2 cores.  The solver and the outputs run on
the :class:`~graph_slam_backend.ros.worker.Worker` thread; the back-end lock is held only to
hand a message to the session, to copy a snapshot, to apply a result, to copy outputs.
``~/optimize`` is a coroutine in its own reentrant callback group awaiting the worker.
Timers and coalescing run on the steady clock; output stamps come from the message stamps.

Parameters
----------
Every parameter comes from :func:`graph_slam_backend.backend.config.parameter_descriptors`
(declared in one loop, validated by :class:`~graph_slam_backend.backend.config.BackendConfig`).
Parameters are dynamically typed so that ``-p keyframe_distance:=1`` (an integer) is
accepted; a bad value is refused with the configuration's message.  Changes at run time:
``optimization_period``, ``publish_tf``, ``graph_file`` and ``autosave_period`` apply at
once (and ``odometry_timeout``, ``odometry_message_type``, ``tf_publish_period``,
``transform_timeout``); the other (back-end) parameters apply at the next ``~/reset``, or at
once while the graph is empty.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Sequence
from typing import Any

from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Path
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from graph_slam_backend.backend.config import BackendConfig, ConfigError
from graph_slam_backend.backend.facade import Backend
from graph_slam_backend.backend.session import LOOP_CLOSURE, ODOMETRY, Session, SessionConfig
from graph_slam_backend.ros import log_bridge
from graph_slam_backend.ros.graph_file import GraphFile, StartupError, initial_backend
from graph_slam_backend.ros.input_health import InputHealth
from graph_slam_backend.ros.inputs import Inputs
from graph_slam_backend.ros.intake import feed_batch, feed_message, pose_limits
from graph_slam_backend.ros.outputs import OutputPublisher, Publishers
from graph_slam_backend.ros.parameters import NodeParameters
from graph_slam_backend.ros.timers import NodeTimers
from graph_slam_backend.ros.worker import Worker, describe
from msg_adapters import RclpyTypes, parse_frame_id_stamp

try:  # a real ROS install has tf2_ros; the PyPI rclpy environment does not
    import tf2_ros
except ImportError:  # pragma: no cover - depends on the installation
    tf2_ros = None

__all__ = ["NODE_NAME", "BackendNode", "StartupError", "main"]

NODE_NAME = "graph_slam_backend"
#: After the message the executor hands over, an input callback takes up to this many
#: more already-queued messages itself (bounded so services and timers still get turns).
ODOMETRY_DRAIN_BATCH = 200


class BackendNode(Node):
    """The graph SLAM back-end node (see the module docstring for its interface).

    Parameters
    ----------
    node_name
        Node name (default :data:`NODE_NAME`).
    **kwargs
        Passed to :class:`rclpy.node.Node` (e.g. ``parameter_overrides``).

    Raises
    ------
    StartupError
        An invalid parameter or an unusable ``graph_file``; the node is destroyed.
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._log_handler = log_bridge._RosLogHandler(self.get_logger())
        self._lock = threading.Lock()  # guards the session and its back-end
        self._odometry_timing = [0.0, None]  # [s in odometry callbacks, monotonic() of last]
        self._pending_config: BackendConfig | None = None
        self._worker: Worker | None = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        try:
            self._start()
        except StartupError:
            self._teardown()
            Node.destroy_node(self)
            raise

    # ------------------------------------------------------------- start-up
    def _start(self) -> None:
        self._params = NodeParameters(self)
        try:
            self._config = cfg = self._params.config()
        except ConfigError as exc:
            raise StartupError(f"invalid parameter: {exc}") from None
        backend = initial_backend(self._config, self._config.graph_file, self.get_logger())
        self._session = Session(backend, parse_frame_id_stamp,
                                SessionConfig(pose_per_message=True))
        self._limits = pose_limits(backend.config)
        self._graph_file = GraphFile(self._session, self._lock,
                                     lambda: self._config.graph_file, self.get_logger())
        self.add_on_set_parameters_callback(self._params.check)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        log_bridge.install(self._log_handler)

        self._health = InputHealth(self._session, self._lock, self.get_logger(),
                                   lambda: self._config.odometry_timeout,
                                   lambda: self._odometry_timing[1])
        self._inputs = Inputs(self, self._on_odometry, self._on_loop_closure, self._health,
                              self._config.odometry_message_type, cfg.odometry_reliability)
        latched = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1,
            reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        publishers = Publishers(
            path=self.create_publisher(Path, "optimized_path", latched),
            pose=self.create_publisher(PoseWithCovarianceStamped, "corrected_pose", 100),
            map_to_odom=self.create_publisher(TransformStamped, "map_to_odom", latched),
            markers=self.create_publisher(MarkerArray, "graph_markers", latched),
            tf_broadcaster=tf2_ros.TransformBroadcaster(self) if tf2_ros else None,
        )
        # ~/optimize suspends (awaits the worker) until the run is over: its own reentrant
        # group, so the default (mutually exclusive) group keeps serving the subscriptions.
        self.create_service(Trigger, "~/optimize", self._srv_optimize,
                            callback_group=ReentrantCallbackGroup())
        self.create_service(Trigger, "~/reset", self._srv_reset)
        self.create_service(Trigger, "~/save_graph", self._srv_save_graph)
        self.create_service(Trigger, "~/stats", self._srv_stats)
        # Wakes the executor when the worker completes an ~/optimize future.
        wakeup = self.create_guard_condition(lambda: None, callback_group=ReentrantCallbackGroup())
        output = OutputPublisher(self._session, self._lock, publishers, RclpyTypes(),
                                 lambda: self.get_clock().now().nanoseconds,
                                 lambda: self._config.publish_tf,
                                 lambda: self._config.transform_timeout,
                                 lambda: self._odometry_timing[1])
        self._worker = Worker(
            self._session, self._lock, output.publish,
            lambda: self._graph_file.save("autosave", only_if_changed=True),
            wakeup.trigger, self.get_logger(), lambda: self.context.ok(),
        )
        self._periodic = NodeTimers(self, self._steady, self._on_optimize_timer,
                                  self._worker.request_save, output.publish_transform)
        self._periodic.update(self._config)
        self.create_timer(1.0, self._check_inputs, clock=self._steady)
        self._worker.start()
        self._wake(self._session.request_outputs)
        self.get_logger().info(
            f"ready: mode {cfg.mode}, {backend.num_keyframes} keyframes, "
            f"{backend.graph.num_edges} edges; optimizing every {cfg.optimization_period} s"
            f"{'' if tf2_ros else '; tf2_ros not available, map->odom only on map_to_odom'}"
        )

    def _check_inputs(self) -> None:
        """Every second: lost messages, silent odometry, the publishers on the input topics."""
        self._health.check()
        self._inputs.check()

    def _wake(self, call: Any, *args: Any) -> None:
        """``call(*args)`` on the session under the lock; wake the worker if it has news."""
        with self._lock:
            call(*args)
            news = self._session.take_news()
        if news:
            self._worker.notify()

    # ------------------------------------------------------------- parameters
    def _on_parameters_set(self, parameters: list[Any]) -> None:
        """Apply accepted changes (see the module docstring for when they take effect)."""
        names, deferred = self._params.changed(parameters)
        if not names:
            return
        self._config = self._params.config()
        if {"odometry_message_type", "odometry_reliability"} & names:
            self._inputs.configure(self._config.odometry_message_type,
                                   self._config.odometry_reliability)
        if deferred:
            with self._lock:
                if self._session.backend.num_keyframes == 0:
                    self._replace_backend(Backend(self._config))
                    deferred = []
                else:
                    self._pending_config = self._config
        if deferred:
            self.get_logger().info(
                f"parameters {', '.join(deferred)} take effect at the next ~/reset"
            )
        self._periodic.update(self._config)

    def _replace_backend(self, backend: Backend) -> None:
        """Drive a new back-end (caller holds the lock)."""
        self._session.replace_backend(backend)
        self._limits = pose_limits(backend.config)
        self._pending_config = None

    # ------------------------------------------------------------- inputs
    def _on_odometry(self, msg: PoseWithCovarianceStamped) -> None:
        """Take one odometry message, then drain the ones already queued (see module doc)."""
        start = time.perf_counter()
        try:
            feed_batch(msg, self._inputs.odometry_drain, lambda m: self._take(ODOMETRY, m),
                       ODOMETRY_DRAIN_BATCH)
        finally:
            self._odometry_timing[0] += time.perf_counter() - start
            self._odometry_timing[1] = time.monotonic()

    def _on_loop_closure(self, msg: PoseWithCovarianceStamped) -> None:
        feed_batch(msg, self._inputs.closure_drain, lambda m: self._take(LOOP_CLOSURE, m),
                   ODOMETRY_DRAIN_BATCH)

    def _take(self, role: str, msg: PoseWithCovarianceStamped) -> None:
        if feed_message(self._session, role, msg, self._limits, self._lock):
            self._worker.notify()

    def _on_optimize_timer(self) -> None:
        self._wake(self._session.tick, time.monotonic_ns())

    # ------------------------------------------------------------- services
    async def _srv_optimize(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        future = Future()
        self._worker.submit(future)
        summary = await future
        if isinstance(summary, Exception):
            response.success, response.message = False, f"optimization failed: {summary}"
        else:
            response.success, response.message = summary.accepted, describe(summary)
        return response

    def _srv_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            backend = None if self._pending_config is None else Backend(self._pending_config)
            self._session.reset(backend)
            self._limits = pose_limits(self._session.backend.config)
            self._pending_config = None
            news = self._session.take_news()
        if news:
            self._worker.notify()
        self.get_logger().info("reset: graph, odometry and queued closures cleared")
        response.success, response.message = True, "reset"
        return response

    def _srv_save_graph(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        response.success, response.message = self._graph_file.save("~/save_graph")
        return response

    def _srv_stats(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = True, json.dumps(self.stats(), sort_keys=True)
        return response

    def stats(self) -> dict[str, Any]:
        """:meth:`Session.stats`, input health, ``graph_file`` save counts and intake timing.

        ``odometry_callback_seconds`` (time spent in odometry callbacks, in total) and
        ``last_odometry_callback_monotonic`` (``time.monotonic()`` at the end of the
        latest one; comparable between processes on one machine), for intake benchmarks.
        """
        with self._lock:
            out = self._session.stats()
            out["last_odometry_stamp"] = self._session.backend.last_odometry_stamp
        out["odometry_callback_seconds"], out["last_odometry_callback_monotonic"] = (
            self._odometry_timing)
        out.update(self._health.stats(), **self._graph_file.counts, **self._inputs.stats())
        return out

    # ------------------------------------------------------------- shutdown
    def _teardown(self) -> None:
        if self._worker is not None:
            self._worker.stop()
        log_bridge.uninstall(self._log_handler)

    def destroy_node(self) -> None:
        """Stop the worker, autosave if enabled, then destroy the node."""
        self._teardown()
        config = getattr(self, "_config", None)
        if config is not None and config.autosave_period > 0.0:
            self._graph_file.save("shutdown", only_if_changed=True)
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the node (:func:`graph_slam_backend.ros.main.main`)."""
    from graph_slam_backend.ros.main import main as run

    return run(args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
