"""The node's two input subscriptions: their types, QoS, drains and events.

* ``odometry``: volatile, keep last :data:`ODOMETRY_QUEUE_DEPTH` (about 2 s at 5 kHz; a
  keep-all queue would grow without bound behind a back-end that cannot keep up).
  ``odometry_reliability``: ``auto`` subscribes reliable, and best effort once a
  best-effort publisher (sensor-data QoS) is on the topic (:meth:`Inputs.check`): a
  best-effort subscription matches reliable and best-effort publishers alike, but drops
  what a new publisher sends before the subscription has matched it, which a reliable one
  recovers.  Its type is ``odometry_message_type``: ``geometry_msgs/
  PoseWithCovarianceStamped`` or ``nav_msgs/Odometry``; ``auto`` follows the publishers on
  the topic (:meth:`Inputs.check`, every second while none is matched).
* ``loop_closure``: reliable, **keep all**: closures are rare and precious, a burst of
  thousands must not overwrite any; the writer then waits for the reader's acknowledgements
  rather than dropping.  A best-effort publisher does not match it (warned about).

Both are overridable through ``qos_overrides`` (for example
``qos_overrides./odometry.subscription.reliability: reliable``).  Each gets a
:class:`~graph_slam_backend.ros.message_feed.QueueDrain` (its callback takes the messages already
queued), an ``incompatible_qos`` event callback
(:meth:`~graph_slam_backend.ros.topic_check.TopicCheck.incompatible_qos`: a warning
naming both QoS) and a ``message_lost`` one
(:meth:`~graph_slam_backend.ros.input_health.InputHealth.message_lost`) when the
middleware supports it (Fast DDS does); without one the loss shows only in the stamps.
Publishers of another type on either topic are warned about (:meth:`Inputs.check`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions

from graph_slam_backend.ros.input_health import InputHealth
from graph_slam_backend.ros.message_feed import QueueDrain
from graph_slam_backend.ros.topic_check import (
    ODOMETRY_TYPES,
    POSE_WITH_COVARIANCE_TYPE,
    TopicCheck,
    detect_odometry_type,
    incompatibility,
)
from graph_slam_backend.session.driver import LOOP_CLOSURE, ODOMETRY

__all__ = ["ODOMETRY_QUEUE_DEPTH", "Inputs"]

#: Odometry subscription depth: 2 s at 5 kHz (overridable through ``qos_overrides``).
ODOMETRY_QUEUE_DEPTH = 10000
#: ``odometry_message_type`` -> message class.
_ODOMETRY_CLASSES = {"pose_with_covariance": PoseWithCovarianceStamped, "odometry": Odometry}


def odometry_qos(reliable: bool) -> QoSProfile:
    """Reliable or best effort, volatile, keep last :data:`ODOMETRY_QUEUE_DEPTH`."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=ODOMETRY_QUEUE_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def closure_qos() -> QoSProfile:
    """Reliable, volatile, keep all."""
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class Inputs:
    """The ``odometry`` and ``loop_closure`` subscriptions of ``node`` and their drains.

    Parameters
    ----------
    node
        The ``rclpy`` node.
    on_odometry, on_loop_closure
        The subscription callbacks.
    health
        Counts the ``message_lost`` events.
    odometry_type
        ``odometry_message_type``: ``auto``, ``pose_with_covariance`` or ``odometry``.
    reliability
        ``odometry_reliability``: ``auto``, ``reliable`` or ``best_effort``.

    Attributes
    ----------
    odometry, loop_closure
        The subscriptions (``odometry`` is replaced when ``auto`` changes its type).
    odometry_drain, closure_drain
        Their :class:`~graph_slam_backend.ros.message_feed.QueueDrain`.
    message_lost
        Whether the middleware reports lost messages.
    wrong_type_publishers
        Publishers of another type on the input topics at the latest :meth:`check`.
    """

    def __init__(self, node: Any, on_odometry: Callable[[Any], None],
                 on_loop_closure: Callable[[Any], None], health: InputHealth,
                 odometry_type: str = "auto", reliability: str = "auto") -> None:
        self._node = node
        self._on_odometry = on_odometry
        self._health = health
        self._auto = odometry_type == "auto"
        self._auto_reliability = reliability == "auto"
        self._reliable = reliability != "best_effort"
        self.topics = TopicCheck(node.get_publishers_info_by_topic, node.get_logger())
        self.message_lost = True
        self.wrong_type_publishers = 0
        self.odometry: Any = None
        self._odometry_kind = "pose_with_covariance" if self._auto else odometry_type
        # odometry first: the executor serves ready subscriptions in creation order, so a
        # closure never overtakes the odometry messages that arrived with it
        self.subscribe_odometry()
        self.loop_closure = self._subscribe(LOOP_CLOSURE, "loop_closure",
                                            PoseWithCovarianceStamped, on_loop_closure,
                                            closure_qos())
        self.closure_drain = self._drain(self.loop_closure, "loop_closure")

    @property
    def odometry_type(self) -> str:
        """The ROS type name the odometry subscription takes."""
        return ODOMETRY_TYPES[self._odometry_kind]

    @property
    def odometry_reliable(self) -> bool:
        """Whether the odometry subscription is reliable."""
        return self._reliable

    def subscribe_odometry(self) -> None:
        """(Re)create the odometry subscription with the current type and reliability.

        ``qos_overrides`` are applied to the first one (rclpy reads them once: they are
        read-only parameters); later ones copy its QoS with the current reliability.  An
        override of the reliability turns ``odometry_reliability: auto`` off.
        """
        first = self.odometry is None
        if first:
            qos = odometry_qos(self._reliable)
        else:
            self._node.destroy_subscription(self.odometry)
            qos = copy.copy(self._odometry_qos)
            qos.reliability = odometry_qos(self._reliable).reliability
        self.odometry = self._subscribe(
            ODOMETRY, "odometry", _ODOMETRY_CLASSES[self._odometry_kind], self._on_odometry,
            qos, overrides=first)
        if first:
            self._odometry_qos = self.odometry.qos_profile
            reliable = self._odometry_qos.reliability == ReliabilityPolicy.RELIABLE
            self._auto_reliability = self._auto_reliability and reliable == self._reliable
            self._reliable = reliable
        self.odometry_drain = self._drain(self.odometry, "odometry")

    def configure(self, odometry_type: str, reliability: str) -> None:
        """Apply new ``odometry_message_type`` / ``odometry_reliability`` values."""
        self._auto, self._auto_reliability = odometry_type == "auto", reliability == "auto"
        kind = self._odometry_kind if self._auto else odometry_type
        reliable = self._reliable if self._auto_reliability else reliability == "reliable"
        if (kind, reliable) != (self._odometry_kind, self._reliable):
            self._odometry_kind, self._reliable = kind, reliable
            self.subscribe_odometry()

    def check(self) -> None:
        """Follow the odometry publishers' type (``auto``), warn about wrong-type publishers.

        ``auto`` re-checks only while no publisher is matched, so a working subscription
        is never replaced.
        """
        topic = self.odometry.topic_name
        publishers = self._node.get_publishers_info_by_topic(topic)
        kind, reliable = self._odometry_kind, self._reliable
        if self._auto and self.odometry.get_publisher_count() == 0:
            found = detect_odometry_type(str(info.topic_type) for info in publishers)
            if found is not None and found != kind:
                self._node.get_logger().info(
                    f"{topic}: the publishers send {ODOMETRY_TYPES[found]}; subscribing with "
                    "that type (odometry_message_type auto)")
                kind = found
        if self._auto_reliability and reliable and any(
                incompatibility(info.qos_profile, self.odometry.qos_profile) == "reliability"
                for info in publishers):
            self._node.get_logger().info(
                f"{topic}: a best-effort publisher is on the topic; subscribing best effort "
                "(odometry_reliability auto)")
            reliable = False
        if (kind, reliable) != (self._odometry_kind, self._reliable):
            self._odometry_kind, self._reliable = kind, reliable
            self.subscribe_odometry()
        self.wrong_type_publishers = (
            self.topics.wrong_types(topic, self.odometry_type)
            + self.topics.wrong_types(self.loop_closure.topic_name, POSE_WITH_COVARIANCE_TYPE))

    def stats(self) -> dict[str, Any]:
        """Return the subscriptions' state for ``~/stats``.

        ``message_lost_events`` (whether the middleware reports lost messages),
        ``odometry_message_type``, ``odometry_reliable``, ``odometry_publishers`` (matched
        now), ``input_wrong_type_publishers`` (at the latest :meth:`check`) and
        ``input_incompatible_qos_events``.
        """
        return {"message_lost_events": self.message_lost,
                "odometry_message_type": self.odometry_type,
                "odometry_reliable": self._reliable,
                "odometry_publishers": self.odometry.get_publisher_count(),
                "input_wrong_type_publishers": self.wrong_type_publishers,
                "input_incompatible_qos_events": self.topics.incompatible_qos_events}

    # ----------------------------------------------------------------- helpers
    def _subscribe(self, role: str, topic: str, msg_class: type,
                   callback: Callable[[Any], None], qos: QoSProfile,
                   overrides: bool = True) -> Any:
        holder: list[Any] = []

        def incompatible(event: Any) -> None:
            if role == ODOMETRY and (self._auto_reliability and self._reliable
                                     or holder[:1] != [self.odometry]):
                return  # check() subscribes best effort within a second; or a replaced one
            if holder:
                sub = holder[0]
                self.topics.incompatible_qos(sub.topic_name, sub.qos_profile, event)

        lost = self._health.callback_for(role) if self.message_lost else None
        try:
            sub = self._create(topic, msg_class, callback, qos, incompatible, lost, overrides)
        except UnsupportedEventTypeError:  # pragma: no cover - depends on the middleware
            self.message_lost = False
            self._node.get_logger().info("the middleware does not report lost messages; "
                                         "odometry loss is estimated from stamp gaps")
            sub = self._create(topic, msg_class, callback, qos, incompatible, None, overrides)
        holder.append(sub)
        return sub

    def _create(self, topic: str, msg_class: type, callback: Callable[[Any], None],
                qos: QoSProfile, incompatible: Callable[[Any], None],
                lost: Callable[[Any], None] | None, overrides: bool) -> Any:
        # no default callbacks: rclpy's generic incompatible-type warning would fire while
        # odometry_message_type auto is still looking for the publishers' type
        events = SubscriptionEventCallbacks(incompatible_qos=incompatible, message_lost=lost,
                                            use_default_callbacks=False)
        return self._node.create_subscription(
            msg_class, topic, callback, qos, event_callbacks=events,
            qos_overriding_options=(QoSOverridingOptions.with_default_policies() if overrides
                                    else None),
        )

    def _drain(self, subscription: Any, topic: str) -> QueueDrain:
        return QueueDrain(subscription, self._node.get_logger(), lambda: self._node.context.ok(),
                          topic)
