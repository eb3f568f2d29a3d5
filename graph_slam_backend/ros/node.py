"""ROS 2 node around the graph SLAM back-end (``ros2 run graph_slam_backend node``).

Glue only: subscriptions, publishers, services, parameters.  What a message, a rejected
message or a timer tick triggers (outputs, coalescing, optimization cadence, counters) is
decided by :class:`~graph_slam_backend.session.driver.Session`, which bag replay uses too;
keyframes, loop closures and covariances by its
:class:`~graph_slam_backend.backend.facade.Backend`.  Messages are read by
:mod:`graph_slam_backend.ros.message_feed`, outputs built by :mod:`graph_slam_backend.ros.outputs`,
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
  poses, after every optimization and on new keyframes (paced by
  :mod:`~graph_slam_backend.session.output_pacing`; sent as CDR bytes,
  :mod:`msg_adapters.serialized`).
* ``corrected_pose`` (``PoseWithCovarianceStamped``): one per odometry message (at most
  ``corrected_pose_max_rate``), in the map with the marginal covariance of its keyframe
  carried forward.
* ``map_to_odom`` (``geometry_msgs/TransformStamped``; transient local, depth 1), every
  ``tf_publish_period`` and on changes, also broadcast on ``/tf`` when ``tf2_ros`` is
  importable and ``publish_tf`` is true.
* ``graph_markers`` (``visualization_msgs/MarkerArray``; transient local, depth 1).
* ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``, every ``diagnostics_period``):
  the statuses ``<node>: odometry``, ``<node>: loop_closure``, ``<node>: optimizer``, levels
  as :mod:`graph_slam_backend.ros.diagnostics` documents them.

Services (``std_srvs/Trigger``): ``~/optimize`` (responds after the run, with the
summary), ``~/reset`` (archives the map beside the save path first, refused if it cannot,
:meth:`~graph_slam_backend.ros.graph_file.GraphFile.reset`), ``~/save_graph`` (g2o + resume
data at ``graph_file``; empty: under ``ROS_HOME``,
:func:`~graph_slam_backend.ros.graph_file.default_graph_file`; never over a file that is not
a save of this back-end), ``~/stats`` (:meth:`Session.stats` and intake timing, as JSON in
``message``), ``~/pause`` and ``~/resume`` (inputs counted but not added while paused,
:mod:`graph_slam_backend.ros.pause`).  All but ``~/stats`` log and count every call.

Threads
-------
One :class:`~rclpy.executors.SingleThreadedExecutor` runs every ROS callback, in order, so
odometry is never reordered; each input callback also takes the messages already queued
on its subscription (``take_message``, up to :data:`ODOMETRY_DRAIN_BATCH`), which raised
the intake from 2-5 kHz to about 20 kHz on 2 cores.  The solver and the outputs run on
the two :class:`~graph_slam_backend.ros.worker.Worker` threads, so no output waits for a solve
(counted in ``~/stats`` as ``optimization_lag_ms``); the back-end lock is held only to
hand a message to the session, to copy a snapshot, to apply a result, to copy outputs.
``~/optimize`` is a coroutine in its own reentrant callback group awaiting the worker.
Timers and coalescing run on the steady clock; output stamps come from the message stamps.

Parameters
----------
Every parameter comes from :func:`graph_slam_backend.params.parameter_table.parameter_descriptors`
(declared in one loop, validated by :class:`~graph_slam_backend.params.config.BackendConfig`).
Parameters are dynamically typed so that ``-p keyframe_distance:=1`` (an integer) is
accepted; a bad value is refused with the configuration's message.  The table's read-only
ones (frames, ``mode``, ``odometry_covariance``, the odometry history caps,
``resume_odometry``, ``graph_file``, ``reset_archives``:
:mod:`graph_slam_backend.params.live_config`) are declared read-only and refused with how
to change them (restart; :class:`~graph_slam_backend.ros.parameters.ReadOnlyRefusal`);
every other change applies at once, to the running back-end too
(:meth:`~graph_slam_backend.backend.facade.Backend.apply_config`), keeping the graph.

Managed node
------------
The body is :class:`~graph_slam_backend.ros.node_core.NodeCore`; :class:`BackendNode`
configures and activates it at construction.  ``node --managed`` runs
:class:`~graph_slam_backend.ros.managed_node.ManagedBackendNode` instead, a lifecycle node
driven through ``~/change_state``.
"""

from __future__ import annotations

from typing import Any

from rclpy.node import Node

from graph_slam_backend.ros.graph_file import StartupError
from graph_slam_backend.ros.node_core import ODOMETRY_DRAIN_BATCH, NodeCore
from graph_slam_backend.ros.parameters import ReadOnlyRefusal

__all__ = ["NODE_NAME", "ODOMETRY_DRAIN_BATCH", "BackendNode", "StartupError"]

NODE_NAME = "graph_slam_backend"


class BackendNode(ReadOnlyRefusal, Node):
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
        try:
            self._core = NodeCore(self)
            self._core.configure()
        except StartupError:
            Node.destroy_node(self)
            raise
        self._core.activate()

    def stats(self) -> dict[str, Any]:
        """Return :meth:`NodeCore.stats <graph_slam_backend.ros.node_core.NodeCore.stats>`."""
        return self._core.stats()

    def destroy_node(self) -> None:
        """Stop the worker, autosave if enabled, then destroy the node."""
        core = getattr(self, "_core", None)
        if core is not None:
            core.shutdown()
        super().destroy_node()
