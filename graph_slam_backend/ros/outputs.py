"""Build and publish the node's outputs from the back-end (rclpy-free: publishers passed in).

The outputs are copied from the back-end under the node's lock; the messages are built and
published without it.  All in ``map_frame``; header stamps are the latest odometry stamp
(the node clock's ``now`` before any odometry).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msg_adapters
from graph_slam_backend.backend.session import Outputs, Session
from graph_slam_backend.geometry import pose_to_pose7

__all__ = ["OutputPublisher", "Publishers"]


@dataclass
class Publishers:
    """The node's output publishers (anything with ``publish(msg)``).

    Attributes
    ----------
    path, markers, pose, map_to_odom
        ``optimized_path``, ``graph_markers``, ``corrected_pose``, ``map_to_odom``.
    tf_broadcaster
        ``tf2_ros.TransformBroadcaster`` (``sendTransform``), or ``None``.
    """

    path: Any
    markers: Any
    pose: Any
    map_to_odom: Any
    tf_broadcaster: Any = None


class OutputPublisher:
    """Publishes what :meth:`Session.take_outputs` asked for.

    Parameters
    ----------
    session, lock
        The driver and the lock that guards it.
    publishers
        Where to publish.
    types
        Message classes (``msg_adapters.RclpyTypes()``).
    clock_ns
        Stamp of the outputs before any odometry (the node clock's ``now``).
    publish_tf
        Whether to broadcast ``map_to_odom`` on ``/tf`` too (read at every publication).
    """

    def __init__(
        self, session: Session, lock: threading.Lock, publishers: Publishers, types: Any,
        clock_ns: Callable[[], int], publish_tf: Callable[[], bool],
    ) -> None:
        self._session = session
        self._lock = lock
        self._pubs = publishers
        self._types = types
        self._clock_ns = clock_ns
        self._publish_tf = publish_tf

    def publish(self, outputs: Outputs) -> None:
        """Copy the outputs under the lock, build and publish the messages without it."""
        graph, pose = outputs.graph, outputs.pose
        with self._lock:
            backend = self._session.backend
            cfg = backend.config
            stamp = backend.last_odometry_stamp
            if graph:
                kf_stamps = backend.keyframe_stamps()
                kf_poses = pose_to_pose7(backend.keyframe_poses(), backend.dim)
                segments = backend.graph_segments()
            corrected = backend.corrected_pose() if pose else None
            map_to_odom = backend.map_to_odom()
        if stamp is None:
            stamp = self._clock_ns()
        types, pubs = self._types, self._pubs
        if graph:
            pubs.path.publish(
                msg_adapters.make_path(types, stamp, cfg.map_frame, kf_stamps, kf_poses)
            )
            pubs.markers.publish(msg_adapters.make_marker_array(
                types, stamp, cfg.map_frame, segments.positions, segments.odometry,
                segments.loops, segments.rejected,
            ))
        if corrected is not None:
            pubs.pose.publish(msg_adapters.make_pose_with_covariance_stamped(
                types, corrected.stamp_ns, cfg.map_frame, corrected.pose, corrected.covariance
            ))
        transform = msg_adapters.make_transform_stamped(
            types, stamp, cfg.map_frame, cfg.odom_frame, map_to_odom
        )
        pubs.map_to_odom.publish(transform)
        if pubs.tf_broadcaster is not None and self._publish_tf():
            pubs.tf_broadcaster.sendTransform(transform)
