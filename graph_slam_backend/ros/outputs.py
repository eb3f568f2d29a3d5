"""Build and publish the node's outputs from the back-end (rclpy-free: publishers passed in).

The outputs are copied from the back-end under the node's lock; the messages are built and
published without it.  All in ``map_frame``; header stamps are the latest odometry stamp
(the node clock's ``now`` before any odometry), but for ``corrected_pose``, one per
odometry message at that message's stamp (:attr:`Outputs.poses`), and ``map_to_odom``
(also on ``/tf``), stamped by :class:`TransformStamps`: ``transform_timeout`` after the
latest odometry stamp, as slam_toolbox does, plus the time since that message arrived, so
that the periodic republication (:meth:`OutputPublisher.publish_transform`, every
``tf_publish_period``) keeps advancing after odometry stops (tf2 ignores a transform whose
stamp repeats, with a ``TF_REPEATED_DATA`` warning).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msg_adapters
from graph_slam_backend.geometry import pose_to_pose7
from graph_slam_backend.session.driver import Outputs, Session

__all__ = ["OutputPublisher", "Publishers", "TransformStamps"]


@dataclass
class Publishers:
    """The node's output publishers (anything with ``publish(msg)``).

    Attributes
    ----------
    path, markers, pose, map_to_odom
        ``optimized_path``, ``graph_markers``, ``corrected_pose``, ``map_to_odom``; the
        first two are handed CDR bytes of their type (``rclpy`` publishes them as they are).
    tf_broadcaster
        ``tf2_ros.TransformBroadcaster`` (``sendTransform``), or ``None``.
    """

    path: Any
    markers: Any
    pose: Any
    map_to_odom: Any
    tf_broadcaster: Any = None


class TransformStamps:
    """Stamps of ``map_to_odom``: strictly increasing while the odometry clock goes forward.

    A stamp is ``latest odometry stamp + transform_timeout + time since it arrived``; one
    not after the previous (same odometry clock) is moved 1 ns after it.  Thread-safe: the
    worker and the periodic timer both publish.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last: tuple[int, int] | None = None  # (odometry stamp, transform stamp)

    def stamp(self, odometry_ns: int, since_arrival_s: float, timeout_s: float) -> int:
        """Stamp of ``map_to_odom`` for the latest odometry stamp ``odometry_ns``."""
        stamp = odometry_ns + int(round((timeout_s + max(0.0, since_arrival_s)) * 1e9))
        with self._lock:
            last = self._last
            if last is not None and odometry_ns >= last[0] and stamp <= last[1]:
                stamp = last[1] + 1
            self._last = (odometry_ns, stamp)
        return stamp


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
    transform_timeout
        The ``transform_timeout`` parameter (s; read at every publication).
    odometry_arrival
        ``monotonic()`` when the latest odometry message was taken, ``None`` before.
    monotonic
        The clock of ``odometry_arrival`` (seconds).
    """

    def __init__(
        self, session: Session, lock: threading.Lock, publishers: Publishers, types: Any,
        clock_ns: Callable[[], int], publish_tf: Callable[[], bool],
        transform_timeout: Callable[[], float] = lambda: 0.0,
        odometry_arrival: Callable[[], float | None] = lambda: None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self._session = session
        self._lock = lock
        self._pubs = publishers
        self._types = types
        self._clock_ns = clock_ns
        self._publish_tf = publish_tf
        self._timeout = transform_timeout
        self._arrival = odometry_arrival
        self._monotonic = monotonic
        self.stamps = TransformStamps()

    def publish(self, outputs: Outputs) -> int:
        """Copy the outputs under the lock, build and publish the messages without it.

        ``map_to_odom`` goes with :attr:`Outputs.graph` and :attr:`Outputs.pose`; the
        per-message :attr:`Outputs.poses` are published alone.  Returns the bytes of the
        path and markers sent (0 without :attr:`Outputs.graph`), for the pacing.
        """
        graph, pose = outputs.graph, outputs.pose
        for corrected in outputs.poses:
            self._publish_pose(corrected)
        return self._publish_graph(graph, pose) if graph or pose else 0

    def publish_transform(self) -> None:
        """Publish ``map_to_odom`` (and ``/tf``) alone: the periodic republication."""
        self._publish_graph(False, False)

    def _publish_pose(self, corrected: Any) -> None:
        self._pubs.pose.publish(msg_adapters.make_pose_with_covariance_stamped(
            self._types, corrected.stamp_ns, self._session.backend.config.map_frame,
            corrected.pose, corrected.covariance,
        ))

    def _publish_graph(self, graph: bool, pose: bool) -> int:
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
            stamp = tf_stamp = self._clock_ns()
        else:
            arrival = self._arrival()
            since = 0.0 if arrival is None else self._monotonic() - arrival
            tf_stamp = self.stamps.stamp(stamp, since, self._timeout())
        types, pubs, size = self._types, self._pubs, 0
        if graph:
            # CDR bytes built with numpy (msg_adapters.serialized): at 100k keyframes the
            # message objects took 2.3 s to build and serialize, the bytes 25 ms.
            path = msg_adapters.encode_path(stamp, cfg.map_frame, kf_stamps, kf_poses)
            pubs.path.publish(path)
            markers = msg_adapters.encode_marker_array(
                types, stamp, cfg.map_frame, segments.positions, segments.odometry,
                segments.loops, segments.rejected,
            )
            pubs.markers.publish(markers)
            size = len(path) + len(markers)
        if corrected is not None:
            self._publish_pose(corrected)
        transform = msg_adapters.make_transform_stamped(
            types, tf_stamp, cfg.map_frame, cfg.odom_frame, map_to_odom
        )
        pubs.map_to_odom.publish(transform)
        if pubs.tf_broadcaster is not None and self._publish_tf():
            pubs.tf_broadcaster.sendTransform(transform)
        return size
