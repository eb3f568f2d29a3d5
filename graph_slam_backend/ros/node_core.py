"""The body of the back-end node, shared by the plain and the managed (lifecycle) node.

:class:`NodeCore` holds everything the node does (the interface is described in
:mod:`graph_slam_backend.ros.node`), in the phases of a managed node's lifecycle:

* construction: the parameters are declared (and checked: an invalid one is a
  :class:`~graph_slam_backend.ros.graph_file.StartupError`) with their callbacks;
* :meth:`NodeCore.configure`: the back-end is built or resumed from ``graph_file``, the
  session, the publishers, the services and the worker thread are created;
* :meth:`NodeCore.activate`: the subscriptions and the timers are created and the outputs
  published (the latched ones again);
* :meth:`NodeCore.deactivate`: subscriptions and timers are destroyed (inputs are not
  received), the graph is kept;
* :meth:`NodeCore.cleanup` (and :meth:`NodeCore.shutdown`): the worker is stopped, the graph
  autosaved (when ``autosave_period`` is set), services and publishers destroyed, the
  back-end dropped.

The plain :class:`~graph_slam_backend.ros.node.BackendNode` configures and activates in its
constructor; :class:`~graph_slam_backend.ros.managed_node.ManagedBackendNode` calls the
phases from its lifecycle transitions and creates lifecycle publishers (silent while
inactive).  Parameter changes are applied at once while configured
(:meth:`~graph_slam_backend.session.driver.Session.apply_config`); read-only ones are
refused, with how to change them (:meth:`NodeCore.refuse_read_only`,
:mod:`graph_slam_backend.ros.parameters`).

The services that change state (``~/optimize``, ``~/reset``, ``~/save_graph``,
``~/pause``, ``~/resume``) log each call and count it (``service_calls_<name>`` in
``~/stats``).  rclpy does not say who called: its executor takes the request header (whose
request id names only the client's DDS writer) and hands the callback the request alone,
so the log line says the caller is unknown (:data:`CALLER`).
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Path
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from graph_slam_backend.params.config import BackendConfig, ConfigError
from graph_slam_backend.ros import log_bridge
from graph_slam_backend.ros.diagnostics import DiagnosticsReport, Limits, to_message
from graph_slam_backend.ros.graph_file import (
    GraphFile,
    StartupError,
    default_graph_file,
    initial_backend,
)
from graph_slam_backend.ros.input_health import InputHealth
from graph_slam_backend.ros.inputs import Inputs
from graph_slam_backend.ros.message_feed import feed_batch, feed_message, pose_limits
from graph_slam_backend.ros.outputs import OutputPublisher, Publishers
from graph_slam_backend.ros.parameters import NodeParameters
from graph_slam_backend.ros.pause import PauseGate
from graph_slam_backend.ros.timers import NodeTimers
from graph_slam_backend.ros.worker import Worker, describe
from graph_slam_backend.session.driver import LOOP_CLOSURE, ODOMETRY, Session, SessionConfig
from msg_adapters import RclpyTypes, parse_frame_id_stamp

try:  # a real ROS install has tf2_ros; the PyPI rclpy environment does not
    import tf2_ros
except ImportError:  # pragma: no cover - depends on the installation
    tf2_ros = None

__all__ = ["CALLER", "ODOMETRY_DRAIN_BATCH", "STATE_SERVICES", "NodeCore"]

#: What the log says of the caller of a service: rclpy (Jazzy) passes callbacks no identity.
CALLER = "caller unknown: rclpy passes service callbacks no client identity"
#: The services that change state: each call is logged and counted.
STATE_SERVICES = ("optimize", "reset", "save_graph", "pause", "resume")

#: After the message the executor hands over, an input callback takes up to this many
#: more already-queued messages itself (bounded so services and timers still get turns).
ODOMETRY_DRAIN_BATCH = 200
#: ``optimized_path``, ``map_to_odom``, ``graph_markers``: the latest one for late joiners.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class NodeCore:
    """The node's body on ``node`` (see the module docstring).

    Parameters
    ----------
    node
        The ``rclpy`` node or lifecycle node it runs on.
    lifecycle
        Create lifecycle publishers (``node.create_lifecycle_publisher``).

    Raises
    ------
    StartupError
        A parameter given at start-up is invalid.
    """

    def __init__(self, node: Any, lifecycle: bool = False) -> None:
        self._node = node
        self._lifecycle = lifecycle
        self._lock = threading.Lock()  # guards the session and its back-end
        self._odometry_timing = [0.0, None]  # [s in odometry callbacks, monotonic() of last]
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._log_handler = log_bridge._RosLogHandler(node.get_logger())
        self._params = NodeParameters(node)
        self._config = self._read_config()
        self._session: Session | None = None
        self._worker: Worker | None = None
        self._inputs: Inputs | None = None
        self._entities: list[tuple[Any, Any]] = []  # (destroy, entity) made by configure()
        self._active: list[Any] = []  # timers made by activate()
        self._service_calls = dict.fromkeys(STATE_SERVICES, 0)
        node.add_on_set_parameters_callback(self._params.check)
        node.add_post_set_parameters_callback(self._on_parameters_set)

    @property
    def configured(self) -> bool:
        """Whether :meth:`configure` ran (and :meth:`cleanup` not since)."""
        return self._session is not None

    @property
    def active(self) -> bool:
        """Whether :meth:`activate` ran (and :meth:`deactivate` not since)."""
        return self._inputs is not None

    def _read_config(self) -> BackendConfig:
        try:
            return self._params.config()
        except ConfigError as exc:
            raise StartupError(f"invalid parameter: {exc}") from None

    # ------------------------------------------------------------- configure / cleanup
    def configure(self) -> None:
        """Build (or resume) the back-end, the publishers, the services and the worker.

        Raises
        ------
        StartupError
            An invalid parameter or an unusable ``graph_file`` (nothing is left created).
        """
        node, logger = self._node, self._node.get_logger()
        self._config = cfg = self._read_config()
        backend = initial_backend(cfg, cfg.graph_file, logger)
        self._session = session = Session(backend, parse_frame_id_stamp,
                                          SessionConfig(pose_per_message=True))
        self._limits = pose_limits(cfg)
        self._graph_file = GraphFile(session, self._lock, lambda: self._config.graph_file,
                                     logger, default_graph_file(node.get_name(),
                                                                node.get_namespace()))
        log_bridge.install(self._log_handler)
        self._health = InputHealth(session, self._lock, logger,
                                   lambda: self._config.odometry_timeout,
                                   lambda: self._odometry_timing[1])
        create, destroy = ((node.create_lifecycle_publisher, node.destroy_lifecycle_publisher)
                           if self._lifecycle else (node.create_publisher, node.destroy_publisher))

        def publisher(*args: Any) -> Any:
            return self._made(create(*args), destroy)

        broadcaster = tf2_ros.TransformBroadcaster(node) if tf2_ros else None
        if broadcaster is not None and hasattr(broadcaster, "pub_tf"):
            self._made(broadcaster.pub_tf, node.destroy_publisher)
        publishers = Publishers(
            path=publisher(Path, "optimized_path", LATCHED),
            pose=publisher(PoseWithCovarianceStamped, "corrected_pose", 100),
            map_to_odom=publisher(TransformStamped, "map_to_odom", LATCHED),
            markers=publisher(MarkerArray, "graph_markers", LATCHED),
            tf_broadcaster=broadcaster,
        )
        self._diagnostics = publisher(DiagnosticArray, "/diagnostics", 10)
        self._report = DiagnosticsReport(node.get_name())
        self._pause = PauseGate()
        # ~/optimize suspends (awaits the worker) until the run is over: its own reentrant
        # group, so the default (mutually exclusive) group keeps serving the subscriptions.
        self._made(node.create_service(Trigger, "~/optimize", self._srv_optimize,
                                       callback_group=ReentrantCallbackGroup()),
                   node.destroy_service)
        for name, callback in (("~/reset", self._srv_reset), ("~/stats", self._srv_stats),
                               ("~/save_graph", self._srv_save_graph),
                               ("~/pause", self._srv_pause), ("~/resume", self._srv_resume)):
            self._made(node.create_service(Trigger, name, callback), node.destroy_service)
        # Wakes the executor when the worker completes an ~/optimize future.
        wakeup = self._made(node.create_guard_condition(
            lambda: None, callback_group=ReentrantCallbackGroup()), node.destroy_guard_condition)
        self._output = OutputPublisher(
            session, self._lock, publishers, RclpyTypes(),
            lambda: node.get_clock().now().nanoseconds,
            lambda: self._config.publish_tf and self.active,
            lambda: self._config.transform_timeout, lambda: self._odometry_timing[1])
        self._worker = Worker(
            session, self._lock, self._output.publish,
            lambda: self._graph_file.save("autosave", only_if_changed=True),
            wakeup.trigger, logger, lambda: node.context.ok(),
        )
        self._worker.start()

    def _made(self, entity: Any, destroy: Any) -> Any:
        """Remember an entity of :meth:`configure` and how :meth:`cleanup` destroys it."""
        self._entities.append((destroy, entity))
        return entity

    def cleanup(self, why: str = "cleanup") -> None:
        """Deactivate, stop the worker, autosave, destroy what :meth:`configure` made.

        The autosave (when ``autosave_period`` is set; ``why`` prefixes its log line) keeps
        the graph that the back-end, dropped last, held.
        """
        self.deactivate()
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        if self.configured and self._config.autosave_period > 0.0:
            self._graph_file.save(why, only_if_changed=True, rescue=True)
        for destroy, entity in reversed(self._entities):
            destroy(entity)
        self._entities.clear()
        log_bridge.uninstall(self._log_handler)
        with self._lock:
            self._session = None

    def shutdown(self) -> None:
        """Run :meth:`cleanup` on the way out (plain node destroyed, shutdown transition)."""
        self.cleanup("shutdown")

    # ------------------------------------------------------------- activate / deactivate
    def activate(self) -> None:
        """Subscribe to the inputs, start the timers, publish the outputs."""
        node, cfg, session = self._node, self._config, self._session
        self._inputs = Inputs(node, self._on_odometry, self._on_loop_closure, self._health,
                              cfg.odometry_message_type, cfg.odometry_reliability)
        self._periodic = NodeTimers(node, self._steady, self._on_optimize_timer,
                                    self._worker.request_save, self._output.publish_transform,
                                    self._publish_diagnostics)
        self._periodic.update(cfg)
        self._active = [node.create_timer(1.0, self._check_inputs, clock=self._steady)]
        self._wake(session.request_outputs)
        backend = session.backend
        node.get_logger().info(
            f"ready: mode {cfg.mode}, {backend.num_keyframes} keyframes, "
            f"{backend.graph.num_edges} edges; optimizing every {cfg.optimization_period} s"
            f"{'' if tf2_ros else '; tf2_ros not available, map->odom only on map_to_odom'}"
        )

    def deactivate(self) -> None:
        """Destroy the subscriptions and the timers; keep the graph."""
        if self._inputs is None:
            return
        for subscription in (self._inputs.odometry, self._inputs.loop_closure):
            self._node.destroy_subscription(subscription)
        self._periodic.stop()
        for timer in self._active:
            self._node.destroy_timer(timer)
        self._inputs, self._active = None, []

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
    def refuse_read_only(self, parameters: list[Any]) -> Any:
        """Return the refusal of a set naming read-only ``parameters``, or ``None``.

        :meth:`NodeParameters.refuse_read_only
        <graph_slam_backend.ros.parameters.NodeParameters.refuse_read_only>`: its reason
        says how to change them.
        """
        return self._params.refuse_read_only(parameters)

    def _on_parameters_set(self, parameters: list[Any]) -> None:
        """Apply accepted changes at once (read-only ones never get here: rclpy refuses them)."""
        names = self._params.changed(parameters)
        if not names:
            return
        self._config = cfg = self._params.config()
        if not self.configured:
            return  # configure() reads them
        with self._lock:
            self._session.apply_config(cfg)
            self._limits = pose_limits(cfg)
        if self.active:
            if {"odometry_message_type", "odometry_reliability"} & names:
                self._inputs.configure(cfg.odometry_message_type, cfg.odometry_reliability)
            self._periodic.update(cfg)
        self._node.get_logger().info(f"parameters applied: {', '.join(sorted(names))}")

    # ------------------------------------------------------------- inputs
    def _on_odometry(self, msg: PoseWithCovarianceStamped) -> None:
        """Take one odometry message, then drain the ones already queued."""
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
        if self._pause.paused:  # counted, not given to the back-end (ros/pause.py)
            with self._lock:
                self._session.set_aside(role)
            return
        if feed_message(self._session, role, msg, self._limits, self._lock):
            self._worker.notify()

    def _on_optimize_timer(self) -> None:
        self._wake(self._session.tick, time.monotonic_ns())

    # ------------------------------------------------------------- services
    def _called(self, name: str) -> None:
        """Count and log a call of the state-changing service ``~/<name>``."""
        self._service_calls[name] += 1
        self._node.get_logger().info(f"~/{name} called ({CALLER})")

    async def _srv_optimize(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        self._called("optimize")
        future = Future()
        self._worker.submit(future)
        summary = await future
        if isinstance(summary, Exception):
            response.success, response.message = False, f"optimization failed: {summary}"
        else:
            response.success, response.message = summary.accepted, describe(summary)
        return response

    def _srv_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Archive the map (:meth:`GraphFile.reset`), then clear it; refused if that fails."""
        self._called("reset")
        ok, message = self._graph_file.reset(self._session.reset)
        if ok:
            self._worker.notify()  # the reset made the (empty) outputs due at once
            self._node.get_logger().info("reset: graph, odometry and queued closures cleared")
        response.success, response.message = ok, message
        return response

    def _srv_save_graph(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        self._called("save_graph")
        response.success, response.message = self._graph_file.save("~/save_graph")
        return response

    def _srv_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Set the inputs aside from now on (:class:`~graph_slam_backend.ros.pause.PauseGate`)."""
        self._called("pause")
        with self._lock:
            counters, keyframes = self._session.counters(), self._session.backend.num_keyframes
            response.message = self._pause.pause(counters, keyframes)
        response.success = True
        self._node.get_logger().info(f"~/pause: {response.message}")
        return response

    def _srv_resume(self, request: Trigger.Request, response: Trigger.Response
                    ) -> Trigger.Response:
        """Add the inputs to the graph again."""
        self._called("resume")
        with self._lock:
            response.message = self._pause.resume(self._session.counters())
        response.success = True
        self._node.get_logger().info(f"~/resume: {response.message}")
        return response

    def _publish_diagnostics(self) -> None:
        """Publish one ``DiagnosticArray`` (the ``diagnostics_period`` timer)."""
        statuses = self._report.statuses(self.stats(), Limits.from_config(self._config))
        self._diagnostics.publish(to_message(
            statuses, self._node.get_clock().now().nanoseconds,
            self._node.get_fully_qualified_name(), DiagnosticArray, DiagnosticStatus, KeyValue))

    def _srv_stats(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = True, json.dumps(self.stats(), sort_keys=True)
        return response

    def stats(self) -> dict[str, Any]:
        """:meth:`Session.stats`, input health, ``graph_file`` save counts and intake timing.

        ``service_calls_<name>``: calls of the state-changing services (:data:`STATE_SERVICES`).

        ``odometry_callback_seconds`` (time spent in odometry callbacks, in total) and
        ``last_odometry_callback_monotonic`` (``time.monotonic()`` at the end of the
        latest one; comparable between processes on one machine), for intake benchmarks;
        ``active``: whether the inputs are subscribed (a managed node's state);
        ``optimization_lag_ms``: the optimizations during which outputs were published
        ahead of their result (:attr:`~graph_slam_backend.ros.worker.Worker.lag`);
        ``optimization_last_ms`` (the latest run's wall time) and ``last_optimization``
        (its ``status``, ``accepted``, ``iterations``, ``chi2_initial``, ``chi2_final``,
        ``message``; null before the first); ``paused``, ``paused_s``, ``pauses``
        (:class:`~graph_slam_backend.ros.pause.PauseGate`).
        """
        with self._lock:
            session = self._session
            out = session.stats()
            out["last_odometry_stamp"] = session.backend.last_odometry_stamp
            out["optimization_last_ms"] = session.run_times.last_ms
            last = session.last_summary
        out["last_optimization"] = None if last is None else {
            "status": str(last.status), "accepted": last.accepted, "iterations": last.iterations,
            "chi2_initial": last.chi2_initial, "chi2_final": last.chi2_final,
            "message": last.message}
        out.update(self._pause.stats())
        out["odometry_callback_seconds"], out["last_odometry_callback_monotonic"] = (
            self._odometry_timing)
        out.update(self._health.stats(), **self._graph_file.counts, active=self.active)
        if self._worker is not None:  # runs during which outputs went out ahead of the result
            out["optimization_lag_ms"] = self._worker.lag.as_dict()
        out.update({f"service_calls_{name}": n for name, n in self._service_calls.items()})
        if self._inputs is not None:
            out.update(self._inputs.stats())
        return out
