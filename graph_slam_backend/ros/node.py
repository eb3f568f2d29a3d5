"""ROS 2 node around the graph SLAM back-end (``ros2 run graph_slam_backend node``).

Thin glue: every decision about keyframes, loop closures, covariances and optimization is
made by :class:`~graph_slam_backend.backend.facade.Backend`; messages are converted by
:mod:`msg_adapters`.  This module only wires topics, services, parameters and threads.

Interface (node name ``graph_slam_backend``; all names relative, so remappable)
---------------------------------------------------------------------------------
Subscriptions (``geometry_msgs/PoseWithCovarianceStamped``, reliable, keep last 1000):

* ``odometry``: pose of ``base_frame`` in ``odom_frame`` at ``header.stamp``.
* ``loop_closure``: pose of the robot at ``header.stamp`` (``t_j``) in the robot frame at
  ``t_i``; ``header.frame_id`` holds ``t_i`` as seconds with nine decimals.

Publications (all in ``map_frame``):

* ``optimized_path`` (``nav_msgs/Path``; reliable, transient local, depth 1): keyframe
  poses, after every optimization and on new keyframes.
* ``corrected_pose`` (``PoseWithCovarianceStamped``): latest odometry pose in the map with
  the marginal covariance of its keyframe carried forward.
* ``map_to_odom`` (``geometry_msgs/TransformStamped``; transient local, depth 1), also
  broadcast on ``/tf`` when ``tf2_ros`` is importable and ``publish_tf`` is true.
* ``graph_markers`` (``visualization_msgs/MarkerArray``; transient local, depth 1).

Services (``std_srvs/Trigger``): ``~/optimize`` (responds after the run, with the
summary), ``~/reset``, ``~/save_graph`` (g2o + resume data at ``graph_file``),
``~/stats`` (counters as JSON in ``message``).

Threads
-------
One :class:`~rclpy.executors.SingleThreadedExecutor` runs every ROS callback, in order, so
odometry is never reordered.  Measured here, it takes messages about 2.5x faster than the
``MultiThreadedExecutor``, whose per-callback thread-pool hand-off dominates at kHz rates.
rclpy's executor still rebuilds its wait set for every message it hands over (a few
hundred microseconds of Python on a busy machine), so the odometry callback, after its
message, takes the messages already queued on its subscription itself (``take_message``,
as the executor does), up to :data:`ODOMETRY_DRAIN_BATCH` per call; that raised the intake
of a trivial callback from 2-5 kHz to about 20 kHz on this 2-core machine.

One worker thread runs the solver (:func:`~graph_slam_backend.backend.facade.run_optimization` on
a snapshot, without the back-end lock) and builds and publishes the outputs, so
subscriptions keep being served during a solve.  The back-end lock is held only to add a
message, for the snapshot copy, to apply the result, and to copy the outputs.
Keyframe- and odometry-triggered outputs are coalesced (:data:`PUBLISH_MIN_INTERVAL_S`,
:data:`PUBLISH_MAX_DUTY`); an optimization, a reset or a resume publishes at once.
``~/optimize`` is a coroutine callback in its own reentrant callback group: it hands a
future to the worker and awaits it (the worker wakes the executor through a guard
condition), so it responds after the run without blocking the executor.

:func:`main` spins the executor in a thread and handles SIGINT/SIGTERM itself (rclpy's
handlers are not installed), so shutdown runs in order while ROS is still up.

Timers (optimization, autosave) run on the steady clock: they pace computation, not
simulated time.  Output stamps come from the message stamps (the node clock only when there
is no odometry yet), so ``use_sim_time`` replays work.

Parameters
----------
Every back-end parameter comes from :func:`graph_slam_backend.backend.config.parameter_descriptors`
(declared in one loop, validated by :class:`~graph_slam_backend.backend.config.BackendConfig`); this
node adds ``graph_file`` and ``autosave_period`` when the table lacks them.  Parameters are
dynamically typed so that ``-p keyframe_distance:=1`` (an integer) is accepted; the
configuration's validation checks types and ranges and a bad value is refused with its
message.  Changes at run time: ``optimization_period``, ``publish_tf``, ``graph_file`` and
``autosave_period`` apply at once; the other (back-end) parameters apply at the next
``~/reset``, or at once while the graph is empty.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

import msg_adapters
from graph_slam_backend.backend.config import BackendConfig, ConfigError, parameter_descriptors
from graph_slam_backend.backend.facade import (
    Backend,
    OptimizationSummary,
    run_optimization,
)
from graph_slam_backend.geometry import pose_to_pose7
from msg_adapters import (
    InvalidPoseError,
    PoseLimits,
    RclpyTypes,
    parse_frame_id_stamp,
    pose_with_covariance_to_arrays,
)

try:  # a real ROS install has tf2_ros; the PyPI rclpy environment does not
    import tf2_ros
except ImportError:  # pragma: no cover - depends on the installation
    tf2_ros = None

__all__ = ["NODE_NAME", "BackendNode", "StartupError", "main"]

NODE_NAME = "graph_slam_backend"

#: Subscription depth: 1 s of odometry at 1 kHz (overridable through ``qos_overrides``).
INPUT_QUEUE_DEPTH = 1000

#: After the message the executor hands over, the odometry callback takes up to this many
#: more already-queued messages itself (bounded so services and timers still get turns).
ODOMETRY_DRAIN_BATCH = 200

#: Keyframe- and odometry-triggered outputs are coalesced to at most one per this interval
#: (optimizations, resets and loads always publish at once) ...
PUBLISH_MIN_INTERVAL_S = 0.05
#: ... and to at most this fraction of the time (a big graph's Path and markers take a while
#: to build, and the worker shares the interpreter with the subscriptions).
PUBLISH_MAX_DUTY = 0.2

#: Identical warnings (same logger and format) are logged at most once per this interval.
WARNING_THROTTLE_S = 1.0


class StartupError(RuntimeError):
    """The node cannot start (invalid parameter, unusable ``graph_file``)."""


# ------------------------------------------------------------------ node-level parameters
def _check_graph_file(value: Any) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"graph_file: must be a string (got {value!r})")
    return value


def _check_autosave_period(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"autosave_period: must be a number (got {value!r})")
    value = float(value)
    if not math.isfinite(value) or value < 0.0:
        raise ConfigError(f"autosave_period: must be finite and >= 0 (got {value!r})")
    return value


@dataclass(frozen=True)
class _NodeParameter:
    name: str
    default: Any
    description: str
    check: Callable[[Any], Any]


#: Parameters of the node itself, declared only if the configuration table lacks them.
NODE_PARAMETERS: tuple[_NodeParameter, ...] = (
    _NodeParameter(
        "graph_file", "",
        "Node: g2o file written by ~/save_graph (resume data next to it, <file>.json). If "
        "set and present at start-up, the node resumes from it. Empty: saving is disabled.",
        _check_graph_file,
    ),
    _NodeParameter(
        "autosave_period", 0.0,
        "Node: seconds between automatic saves to graph_file (also saved at shutdown); "
        "0 disables autosave.",
        _check_autosave_period,
    ),
)

#: Configuration fields that the node applies at once when changed at run time.
_LIVE_CONFIG_FIELDS = frozenset({"optimization_period", "publish_tf"})


# ------------------------------------------------------------------------------ logging
class _RosLogHandler(logging.Handler):
    """Forward the back-end's :mod:`logging` records to the node's rcl logger.

    Warnings are throttled per format string and leading arguments (all but the last one,
    the detail), i.e. per kind of rejection: a stream of bad messages would otherwise flood
    the log.  The count of suppressed ones is added to the next one let through.
    """

    def __init__(self, logger: Any, throttle_s: float = WARNING_THROTTLE_S) -> None:
        super().__init__(level=logging.INFO)
        self._logger = logger
        self._throttle_s = throttle_s
        self._last: dict[tuple[str, str, str], float] = {}
        self._suppressed: dict[tuple[str, str, str], int] = {}
        self._guard = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if record.levelno >= logging.WARNING:
                args = record.args if isinstance(record.args, tuple) else ()
                key = (record.name, str(record.msg), repr(args[:-1]))  # all but the detail
                now = time.monotonic()
                with self._guard:
                    if now - self._last.get(key, -math.inf) < self._throttle_s:
                        self._suppressed[key] = self._suppressed.get(key, 0) + 1
                        return
                    self._last[key] = now
                    skipped = self._suppressed.pop(key, 0)
                if skipped:
                    text += f" ({skipped} similar messages suppressed)"
            if record.levelno >= logging.ERROR:
                self._logger.error(text)
            elif record.levelno >= logging.WARNING:
                self._logger.warning(text)
            elif record.levelno >= logging.INFO:
                self._logger.info(text)
            else:
                self._logger.debug(text)
        except Exception:  # logging must never raise into the caller
            self.handleError(record)


# ---------------------------------------------------------------------------------- node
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
        self._types = RclpyTypes()
        self._log_handler = _RosLogHandler(self.get_logger())
        self._backend_logger = logging.getLogger("graph_slam_backend")
        self._lock = threading.Lock()  # guards self._backend and the back-end's state
        self._wake = threading.Condition()  # worker requests (below), never with _lock held
        self._requests = _Requests()
        self._node_counters: dict[str, int] = {}
        # [seconds spent in odometry callbacks, time.monotonic() of the latest one]
        self._odometry_timing = [0.0, math.nan]
        self._pending_config: BackendConfig | None = None
        self._saved_key: tuple | None = None
        self._optimize_timer: Any = None
        self._autosave_timer: Any = None
        self._timer_periods: tuple[float, float] | None = None
        self._worker: threading.Thread | None = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        try:
            self._start()
        except StartupError:
            self._teardown()
            Node.destroy_node(self)
            raise

    # ------------------------------------------------------------- start-up
    def _start(self) -> None:
        self._config_names = [d.name for d in parameter_descriptors()]
        self._node_params = {p.name: p for p in NODE_PARAMETERS if p.name not in self._config_names}
        rows = [(d.name, d.default, d.description) for d in parameter_descriptors()]
        rows += [(p.name, p.default, p.description) for p in self._node_params.values()]
        for name, default, description in rows:
            self.declare_parameter(
                name, default, ParameterDescriptor(description=description, dynamic_typing=True)
            )
        try:
            config, settings = self._validate(self._parameter_values())
        except ConfigError as exc:
            raise StartupError(f"invalid parameter: {exc}") from None
        self._config, self._settings = config, settings  # latest accepted parameters
        self._set_backend(self._initial_backend(config, settings["graph_file"]))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)

        self._backend_logger.addHandler(self._log_handler)
        self._backend_logger.setLevel(logging.INFO)
        self._backend_logger.propagate = False

        inputs = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=INPUT_QUEUE_DEPTH,
            reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
        )
        latched = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1,
            reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        overrides = QoSOverridingOptions.with_default_policies()
        self._odometry_sub = self.create_subscription(
            PoseWithCovarianceStamped, "odometry", self._on_odometry, inputs,
            qos_overriding_options=overrides,
        )
        self._drain_odometry = True
        self.create_subscription(
            PoseWithCovarianceStamped, "loop_closure", self._on_loop_closure, inputs,
            qos_overriding_options=overrides,
        )
        self._path_pub = self.create_publisher(Path, "optimized_path", latched)
        self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, "corrected_pose", 10)
        self._tf_pub = self.create_publisher(TransformStamped, "map_to_odom", latched)
        self._marker_pub = self.create_publisher(MarkerArray, "graph_markers", latched)
        self._tf_broadcaster = tf2_ros.TransformBroadcaster(self) if tf2_ros else None

        # ~/optimize suspends (awaits the worker) until the run is over: its own reentrant
        # group, so the default (mutually exclusive) group keeps serving the subscriptions.
        self.create_service(Trigger, "~/optimize", self._srv_optimize,
                            callback_group=ReentrantCallbackGroup())
        self.create_service(Trigger, "~/reset", self._srv_reset)
        self.create_service(Trigger, "~/save_graph", self._srv_save_graph)
        self.create_service(Trigger, "~/stats", self._srv_stats)
        # Wakes the executor when the worker completes an ~/optimize future.
        self._executor_wakeup = self.create_guard_condition(
            lambda: None, callback_group=ReentrantCallbackGroup()
        )
        self._make_timers()

        self._worker = threading.Thread(target=self._run_worker, name="optimizer", daemon=True)
        self._worker.start()
        self._request(graph=True, pose=True, now=True)
        backend = self._backend
        self.get_logger().info(
            f"ready: mode {config.mode}, {backend.num_keyframes} keyframes, "
            f"{backend.graph.num_edges} edges; optimizing every {config.optimization_period} s"
            f"{'' if tf2_ros else '; tf2_ros not available, map->odom only on map_to_odom'}"
        )

    def _parameter_values(self) -> dict[str, Any]:
        names = self._config_names + list(self._node_params)
        return {name: self.get_parameter(name).value for name in names}

    def _validate(self, values: dict[str, Any]) -> tuple[BackendConfig, dict[str, Any]]:
        """Validated configuration and node settings from ``{name: value}``.

        Raises
        ------
        ConfigError
        """
        config = BackendConfig(**{name: values[name] for name in self._config_names})
        settings = {name: p.check(values[name]) for name, p in self._node_params.items()}
        for p in NODE_PARAMETERS:  # taken from the configuration table when it has them
            if p.name not in settings:
                settings[p.name] = p.check(getattr(config, p.name))
        return config, settings

    def _initial_backend(self, config: BackendConfig, graph_file: str) -> Backend:
        path = os.path.expanduser(graph_file) if graph_file else ""
        if not path or not os.path.exists(path):
            return Backend(config)
        try:
            backend = Backend.load(path, config)
        except Exception as exc:  # any unreadable / foreign file: refuse to overwrite it
            raise StartupError(
                f"graph_file {path!r}: cannot resume from it ({exc}); move it away or set "
                f"graph_file to another path"
            ) from None
        self.get_logger().info(
            f"resumed from {path}: {backend.num_keyframes} keyframes, "
            f"{backend.graph.num_edges} edges"
        )
        return backend

    def _set_backend(self, backend: Backend) -> None:
        """Install a back-end (caller holds the lock, or no other thread runs yet)."""
        self._backend = backend
        max_translation = getattr(backend.config, "max_translation", None)
        self._pose_limits = (
            PoseLimits(max_translation=max_translation) if max_translation else PoseLimits()
        )

    def _make_timers(self) -> None:
        """(Re)create the optimization and autosave timers if their periods changed."""
        periods = (self._config.optimization_period, self._settings["autosave_period"])
        if periods == self._timer_periods:
            return
        self._timer_periods = periods
        for timer in (self._optimize_timer, self._autosave_timer):
            if timer is not None:
                self.destroy_timer(timer)
        self._optimize_timer = self.create_timer(
            self._config.optimization_period, self._on_optimize_timer,
            clock=self._steady,
        )
        self._autosave_timer = None
        period = self._settings["autosave_period"]
        if period > 0.0:
            self._autosave_timer = self.create_timer(
                period, self._on_autosave_timer, clock=self._steady
            )

    # ------------------------------------------------------------- parameters
    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Refuse a change that would make the configuration invalid."""
        known = set(self._config_names) | set(self._node_params)
        changes = {p.name: p.value for p in parameters if p.name in known}
        if not changes:
            return SetParametersResult(successful=True)
        values = {**self._parameter_values(), **changes}
        try:
            self._validate(values)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, parameters: list[Parameter]) -> None:
        """Apply accepted changes (see the module docstring for when they take effect)."""
        names = {p.name for p in parameters} & set(self._config_names)
        if not names and not {p.name for p in parameters} & set(self._node_params):
            return
        self._config, self._settings = self._validate(self._parameter_values())
        deferred = sorted(names - _LIVE_CONFIG_FIELDS)
        if deferred:
            with self._lock:
                if self._backend.num_keyframes == 0:
                    self._set_backend(Backend(self._config))
                    self._pending_config = None
                    deferred = []
                else:
                    self._pending_config = self._config
        if deferred:
            self.get_logger().info(
                f"parameters {', '.join(deferred)} take effect at the next ~/reset"
            )
        self._make_timers()

    # ------------------------------------------------------------- inputs
    def _count(self, name: str) -> None:
        self._node_counters[name] = self._node_counters.get(name, 0) + 1

    def _reject_message(self, topic: str, reason: str, detail: str) -> None:
        self._count(f"{topic}_invalid_{reason}")
        self._backend_logger.warning("%s message rejected (%s): %s", topic, reason, detail)

    def _read(self, topic: str, msg: PoseWithCovarianceStamped) -> tuple | None:
        """``(stamp_ns, frame_id, pose7, cov6)`` of a message, or None (rejected, counted)."""
        try:
            return pose_with_covariance_to_arrays(msg, self._pose_limits)
        except InvalidPoseError as exc:
            self._reject_message(topic, exc.reason, str(exc))
        except (ValueError, TypeError) as exc:
            self._reject_message(topic, "bad_message", str(exc))
        return None

    def _on_odometry(self, msg: PoseWithCovarianceStamped) -> None:
        """Take one odometry message, then drain the ones already queued (see module doc)."""
        start = time.perf_counter()
        try:
            self._odometry(msg)
            for _ in range(ODOMETRY_DRAIN_BATCH):
                msg = self._take_queued_odometry()
                if msg is None:
                    break
                self._odometry(msg)
        finally:
            self._odometry_timing[0] += time.perf_counter() - start
            self._odometry_timing[1] = time.monotonic()

    def _take_queued_odometry(self) -> PoseWithCovarianceStamped | None:
        """The next queued odometry message, taken as the executor takes it, or None."""
        if not self._drain_odometry:
            return None
        sub = self._odometry_sub
        try:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except Exception as exc:  # shutting down, or an rclpy without this API
            if self.context.ok():
                self._drain_odometry = False
                self.get_logger().warning(
                    f"odometry: taking queued messages in the callback failed ({exc!r}); "
                    "one message per executor wake-up from now on"
                )
            return None
        return None if taken is None else taken[0]

    def _odometry(self, msg: PoseWithCovarianceStamped) -> None:
        self._count("odometry_messages")
        try:
            arrays = self._read("odometry", msg)
            if arrays is None:
                return
            stamp, frame_id, pose7, cov6 = arrays
            with self._lock:
                outcome = self._backend.add_odometry(stamp, pose7, cov6, frame_id=frame_id)
            if outcome.accepted:
                new_graph = outcome.keyframe is not None or outcome.closures_added > 0
                self._request(graph=new_graph, pose=True)
        except Exception as exc:  # a bug must not take the subscription down
            self._reject_message("odometry", "internal_error", repr(exc))

    def _on_loop_closure(self, msg: PoseWithCovarianceStamped) -> None:
        self._count("loop_closure_messages")
        try:
            arrays = self._read("loop_closure", msg)
            if arrays is None:
                return
            stamp_j, frame_id, pose7, cov6 = arrays
            try:
                stamp_i = parse_frame_id_stamp(frame_id)
            except ValueError as exc:
                self._reject_message("loop_closure", "bad_frame_id", f"header.frame_id: {exc}")
                return
            with self._lock:
                outcome = self._backend.add_loop_closure(stamp_i, stamp_j, pose7, cov6)
            if outcome.status != "queued":  # accepted, or rejected: shown in the markers
                self._request(graph=True)
        except Exception as exc:  # a bug must not take the subscription down
            self._reject_message("loop_closure", "internal_error", repr(exc))

    # ------------------------------------------------------------- timers
    def _on_optimize_timer(self) -> None:
        self._request(optimize=True)

    def _on_autosave_timer(self) -> None:
        self._request(save=True)

    # ------------------------------------------------------------- services
    async def _srv_optimize(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        future = Future()
        with self._wake:
            self._requests.futures.append(future)
            self._wake.notify()
        summary = await future
        if isinstance(summary, Exception):
            response.success, response.message = False, f"optimization failed: {summary}"
        else:
            response.success, response.message = summary.accepted, _describe(summary)
        return response

    def _srv_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            if self._pending_config is not None:
                self._set_backend(Backend(self._pending_config))
                self._pending_config = None
            else:
                self._backend.reset()
        self._request(graph=True, pose=True, now=True)
        self.get_logger().info("reset: graph, odometry and queued closures cleared")
        response.success, response.message = True, "reset"
        return response

    def _srv_save_graph(
        self, request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        response.success, response.message = self._save("~/save_graph")
        return response

    def _srv_stats(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = True, json.dumps(self.stats(), sort_keys=True)
        return response

    def stats(self) -> dict[str, Any]:
        """Counters of the node and the back-end, and the graph size.

        Also ``odometry_callback_seconds`` (time spent in odometry callbacks, in total) and
        ``last_odometry_callback_monotonic`` (``time.monotonic()`` at the end of the
        latest one; comparable between processes on one machine), for intake benchmarks.
        """
        with self._lock:
            backend = self._backend
            out: dict[str, Any] = dict(backend.counters)
            out.update(
                keyframes=backend.num_keyframes,
                edges=backend.graph.num_edges,
                pending_closures=backend.pending_closures,
                needs_optimization=backend.needs_optimization,
            )
        out.update(self._node_counters)
        busy, last = self._odometry_timing
        out["odometry_callback_seconds"] = busy
        out["last_odometry_callback_monotonic"] = None if math.isnan(last) else last
        return out

    def _save_key(self) -> tuple:
        """Changes whenever the saved state would (caller holds the lock)."""
        b = self._backend
        return (id(b), b.num_keyframes, b.graph.num_edges, b.last_odometry_stamp,
                b.pending_closures, b.counters.get("optimizations"))

    def _save(self, why: str, only_if_changed: bool = False) -> tuple[bool, str]:
        """Save the back-end to ``graph_file`` (``Backend.save``: atomic g2o + resume data)."""
        path = self._settings["graph_file"]
        if not path:
            return False, "graph_file parameter is empty: nothing to save to"
        path = os.path.expanduser(path)
        try:
            with self._lock:
                if self._backend.num_keyframes == 0:  # read_g2o refuses a file without poses
                    return False, f"the graph is empty: nothing saved ({path} left as it is)"
                key = (path, self._save_key())
                if only_if_changed and key == self._saved_key:
                    return True, "unchanged since the last save"
                sidecar = self._backend.save(path)
                self._saved_key = key
                size = (self._backend.num_keyframes, self._backend.graph.num_edges)
        except Exception as exc:
            self.get_logger().error(f"{why}: saving to {path} failed: {exc}")
            return False, f"saving to {path} failed: {exc}"
        message = f"saved {size[0]} keyframes, {size[1]} edges to {path} (resume data {sidecar})"
        self.get_logger().info(f"{why}: {message}")
        return True, message

    # ------------------------------------------------------------- worker thread
    def _request(
        self, *, graph: bool = False, pose: bool = False, optimize: bool = False,
        save: bool = False, now: bool = False,
    ) -> None:
        """Ask the worker for outputs / an optimization / a save (cheap, any thread)."""
        r = self._requests
        if (graph <= r.graph and pose <= r.pose and optimize <= r.optimize
                and save <= r.save and now <= r.now):
            return  # already requested: skip the condition variable
        with self._wake:
            r.graph |= graph
            r.pose |= pose
            r.optimize |= optimize
            r.save |= save
            r.now |= now
            self._wake.notify()

    def _run_worker(self) -> None:
        r = self._requests
        next_publish = -math.inf  # time.monotonic() before which coalesced outputs wait
        while True:
            with self._wake:
                while True:
                    if r.stop:
                        return
                    if r.futures or r.optimize or r.save or r.now:
                        break
                    if r.graph or r.pose:
                        wait = next_publish - time.monotonic()
                        if wait <= 0.0:
                            break
                        self._wake.wait(wait)
                    else:
                        self._wake.wait()
                futures, r.futures = r.futures, []
                periodic, save, r.optimize, r.save = r.optimize, r.save, False, False
            summary: OptimizationSummary | Exception | None = None
            try:
                if futures or periodic:
                    summary = self._optimize(force=bool(futures))
                with self._wake:
                    done = summary is not None
                    graph, pose = r.graph or r.now or done, r.pose or r.now or done
                    r.graph = r.pose = r.now = False
                if graph or pose:
                    began = time.monotonic()
                    self._publish(graph=graph, pose=pose)
                    took = time.monotonic() - began
                    next_publish = began + max(PUBLISH_MIN_INTERVAL_S, took / PUBLISH_MAX_DUTY)
                if save:
                    self._save("autosave", only_if_changed=True)
            except Exception as exc:
                if not self.context.ok():
                    return  # shutting down: publishers are gone
                self.get_logger().error(f"worker: {exc!r}")
                summary = summary if summary is not None else exc
            if futures:  # after publishing, so the caller's next read sees the new path
                for future in futures:
                    future.set_result(summary)
                self._executor_wakeup.trigger()

    def _optimize(self, force: bool) -> OptimizationSummary | Exception | None:
        """One optimization: snapshot under the lock, solve without it, apply under it."""
        with self._lock:
            backend = self._backend
            if not force and not backend.needs_optimization:
                return None
            snapshot = backend.prepare_optimization()
        try:
            result = run_optimization(snapshot)
        except Exception as exc:
            self.get_logger().error(f"optimization raised: {exc!r}")
            return exc
        with self._lock:
            if backend is not self._backend:  # replaced by ~/reset or a parameter change
                return RuntimeError("the back-end was reset during the optimization")
            return backend.apply_optimization(snapshot, result)

    def _publish(self, graph: bool, pose: bool) -> None:
        """Copy the outputs under the lock, build and publish the messages without it."""
        with self._lock:
            backend = self._backend
            cfg = backend.config
            stamp = backend.last_odometry_stamp
            if graph:
                kf_stamps = backend.keyframe_stamps()
                kf_poses = pose_to_pose7(backend.keyframe_poses(), backend.dim)
                segments = backend.graph_segments()
            corrected = backend.corrected_pose() if pose else None
            map_to_odom = backend.map_to_odom()
        if stamp is None:
            stamp = self.get_clock().now().nanoseconds
        types = self._types
        if graph:
            self._path_pub.publish(
                msg_adapters.make_path(types, stamp, cfg.map_frame, kf_stamps, kf_poses)
            )
            self._marker_pub.publish(msg_adapters.make_marker_array(
                types, stamp, cfg.map_frame, segments.positions, segments.odometry,
                segments.loops, segments.rejected,
            ))
        if corrected is not None:
            self._pose_pub.publish(msg_adapters.make_pose_with_covariance_stamped(
                types, corrected.stamp_ns, cfg.map_frame, corrected.pose, corrected.covariance
            ))
        transform = msg_adapters.make_transform_stamped(
            types, stamp, cfg.map_frame, cfg.odom_frame, map_to_odom
        )
        self._tf_pub.publish(transform)
        if self._tf_broadcaster is not None and self._config.publish_tf:
            self._tf_broadcaster.sendTransform(transform)

    # ------------------------------------------------------------- shutdown
    def _teardown(self) -> None:
        with self._wake:
            self._requests.stop = True
            self._wake.notify()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout=10.0)
        if self._log_handler in self._backend_logger.handlers:
            self._backend_logger.removeHandler(self._log_handler)
            self._backend_logger.propagate = True

    def destroy_node(self) -> None:
        """Stop the worker, autosave if enabled, then destroy the node."""
        self._teardown()
        if getattr(self, "_settings", {}).get("autosave_period", 0.0) > 0.0:
            self._save("shutdown", only_if_changed=True)
        super().destroy_node()


@dataclass
class _Requests:
    """Work for the worker thread; guarded by ``BackendNode._wake``."""

    graph: bool = False  # publish path + markers (+ pose outputs)
    pose: bool = False  # publish corrected pose + map->odom
    optimize: bool = False  # periodic: optimize if the graph changed
    save: bool = False  # autosave
    now: bool = False  # publish without waiting for the coalescing interval
    stop: bool = False
    futures: list[Future] | None = None

    def __post_init__(self) -> None:
        self.futures = []


def _describe(summary: OptimizationSummary) -> str:
    """One-line summary of an optimization for the ``~/optimize`` response."""
    return (
        f"{summary.status}: {summary.keyframes} keyframes, {summary.edges} edges, "
        f"{summary.iterations} iterations, chi2 {summary.chi2_initial:.9g} -> "
        f"{summary.chi2_final:.9g}, {summary.time_ms:.1f} ms"
        + (f", {summary.rebased} newer keyframes re-based" if summary.rebased else "")
        + (f" ({summary.message})" if summary.message else "")
    )


def _spin(executor: SingleThreadedExecutor, failures: list[BaseException]) -> None:
    """Spin until the executor is shut down; record an escaping exception."""
    try:
        executor.spin()
    except ExternalShutdownException:
        pass
    except BaseException as exc:  # reported by main()
        failures.append(exc)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run graph_slam_backend node``; returns the exit code.

    SIGINT and SIGTERM are handled here, not by rclpy, so that shutdown runs in order
    while ROS is still up: stop the executor, stop the worker, autosave (if enabled),
    destroy the node, shut rclpy down.  The executor spins in a thread; the main thread
    waits for a signal.

    Returns
    -------
    int
        0 after SIGINT / SIGTERM, 1 when ROS cannot start or the executor failed, 2 for an
        invalid parameter or ``graph_file``.
    """
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # e.g. an unreadable --params-file
        print(f"{NODE_NAME}: cannot initialize ROS: {exc}", file=sys.stderr)
        return 1
    try:
        node = BackendNode()
    except StartupError as exc:
        rclpy.logging.get_logger(NODE_NAME).error(str(exc))
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    failures: list[BaseException] = []
    spinner = threading.Thread(target=_spin, args=(executor, failures), name="executor")
    spinner.start()
    while not stop.wait(0.5) and spinner.is_alive():
        pass
    executor.shutdown(timeout_sec=5.0)
    spinner.join(timeout=5.0)
    code = 0
    if failures:
        node.get_logger().error(f"executor stopped: {failures[0]!r}")
        code = 1
    try:
        node.destroy_node()
    except Exception as exc:  # never a traceback on the way out
        print(f"{NODE_NAME}: error during shutdown: {exc}", file=sys.stderr)
        code = code or 1
    rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
