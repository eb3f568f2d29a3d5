"""Hand the node's input messages to the :class:`~graph_slam_backend.session.driver.Session`.

rclpy-free: works on any ``geometry_msgs/PoseWithCovarianceStamped`` or (odometry)
``nav_msgs/Odometry`` object (rclpy or rosbags), read by :mod:`msg_adapters`; an
``Odometry``'s ``child_frame_id`` is checked against ``base_frame`` by the back-end.  The
node calls :func:`feed_message` from its subscription callbacks; the tests call it without
DDS.  A message the reader refuses is counted by the session
(``<odometry|closures>_rejected_<reason>``), as is one whose handling raised
(``internal_error``: a bug must not take the subscription down).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import LOOP_CLOSURE, ODOMETRY, Session
from graph_slam_backend.validation.reasons import Reason
from msg_adapters import PoseLimits, odometry_to_arrays, pose_with_covariance_to_arrays

__all__ = ["QueueDrain", "feed_batch", "feed_message", "pose_limits"]

_NO_LOCK = contextlib.nullcontext()


def pose_limits(config: BackendConfig) -> PoseLimits:
    """Return the readers' acceptance limits for a configuration (its ``max_translation``)."""
    return PoseLimits(max_translation=config.max_translation)


def feed_message(
    session: Session,
    role: str,
    msg: Any,
    limits: PoseLimits,
    lock: contextlib.AbstractContextManager = _NO_LOCK,
) -> bool:
    """Read one input message and hand it to ``session`` (under ``lock``).

    Parameters
    ----------
    session
        The driver.
    role
        :data:`~graph_slam_backend.session.driver.ODOMETRY` or
        :data:`~graph_slam_backend.session.driver.LOOP_CLOSURE`.
    msg
        A ``PoseWithCovarianceStamped`` (or, for odometry, a ``nav_msgs/Odometry``, told
        apart by its ``child_frame_id``); for a loop closure ``header.frame_id`` holds
        ``t_i`` as seconds with nine decimals.
    limits
        Pose acceptance limits (:func:`pose_limits`).
    lock
        Held while the session is called (the message is read without it).

    Returns
    -------
    bool
        Whether outputs or an optimization became due (wake the worker).
    """
    try:
        try:
            if role == ODOMETRY and hasattr(msg, "child_frame_id"):
                stamp, frame_id, child, pose7, cov6 = odometry_to_arrays(msg, limits)
            else:
                child = None
                stamp, frame_id, pose7, cov6 = pose_with_covariance_to_arrays(msg, limits)
        except (ValueError, TypeError) as exc:
            with lock:
                session.reject_error(role, exc)
                return session.take_news()
        with lock:
            if role == ODOMETRY:
                session.odometry(stamp, pose7, cov6, frame_id=frame_id, child_frame_id=child)
            elif role == LOOP_CLOSURE:
                session.loop_closure(stamp, frame_id, pose7, cov6)
            else:
                raise ValueError(f"unknown input role {role!r}")
            return session.take_news()
    except Exception as exc:  # a bug must not take the subscription down
        with lock:
            session.reject(role, Reason.INTERNAL_ERROR, repr(exc))
        return False


class QueueDrain:
    """Takes the messages already queued on a subscription, as the executor takes them.

    rclpy's executor rebuilds its wait set for every message it hands over; a callback
    that takes the queued messages itself avoids that per message.  If taking fails while
    ROS is up (an rclpy without this API), it warns once and stops trying.

    Parameters
    ----------
    subscription
        The ``rclpy`` subscription (``handle``, ``msg_type``, ``raw``).
    logger
        The node's logger.
    running
        False once ROS shuts down.
    topic
        Named in the warning.
    """

    def __init__(self, subscription: Any, logger: Any, running: Callable[[], bool],
                 topic: str = "odometry") -> None:
        self._sub = subscription
        self._logger = logger
        self._running = running
        self._topic = topic
        self.enabled = True

    def take(self) -> Any:
        """Take the next queued message, or return ``None``."""
        if not self.enabled:
            return None
        sub = self._sub
        try:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except Exception as exc:  # shutting down, or an rclpy without this API
            if self._running():
                self.enabled = False
                self._logger.warning(
                    f"{self._topic}: taking queued messages in the callback failed ({exc!r}); "
                    "one message per executor wake-up from now on"
                )
            return None
        return None if taken is None else taken[0]


def feed_batch(first: Any, drain: QueueDrain, take: Callable[[Any], None], limit: int) -> int:
    """``take(first)``, then up to ``limit`` messages already queued; return how many in all."""
    take(first)
    for count in range(1, limit + 1):
        msg = drain.take()
        if msg is None:
            return count
        take(msg)
    return limit + 1
