"""The node's two input subscriptions: their QoS, drains and message-lost events.

* ``odometry``: reliable, keep last :data:`ODOMETRY_QUEUE_DEPTH` (about 2 s at 5 kHz; a
  keep-all queue would grow without bound behind a back-end that cannot keep up).
* ``loop_closure``: reliable, **keep all**: closures are rare and precious, a burst of
  thousands must not overwrite any; the writer then waits for the reader's acknowledgements
  rather than dropping.

Both are overridable through ``qos_overrides``.  Each gets a
:class:`~graph_slam_backend.ros.intake.QueueDrain` (its callback takes the messages already
queued) and a ``message_lost`` event callback
(:meth:`~graph_slam_backend.ros.input_health.InputHealth.message_lost`) when the
middleware supports it (Fast DDS does); without one the loss shows only in the stamps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions

from graph_slam_backend.backend.session import LOOP_CLOSURE, ODOMETRY
from graph_slam_backend.ros.input_health import InputHealth
from graph_slam_backend.ros.intake import QueueDrain

__all__ = ["ODOMETRY_QUEUE_DEPTH", "Inputs", "create_inputs"]

#: Odometry subscription depth: 2 s at 5 kHz (overridable through ``qos_overrides``).
ODOMETRY_QUEUE_DEPTH = 10000


@dataclass
class Inputs:
    """The subscriptions and their drains (``message_lost``: whether events are reported)."""

    odometry: Any
    loop_closure: Any
    odometry_drain: QueueDrain
    closure_drain: QueueDrain
    message_lost: bool


def _subscribe(node: Any, topic: str, callback: Callable[[Any], None], qos: QoSProfile,
               lost: Callable[[Any], None] | None) -> Any:
    events = SubscriptionEventCallbacks(message_lost=lost) if lost else None
    return node.create_subscription(
        PoseWithCovarianceStamped, topic, callback, qos, event_callbacks=events,
        qos_overriding_options=QoSOverridingOptions.with_default_policies(),
    )


def create_inputs(node: Any, on_odometry: Callable[[Any], None],
                  on_loop_closure: Callable[[Any], None], health: InputHealth) -> Inputs:
    """Create the ``odometry`` and ``loop_closure`` subscriptions on ``node``."""
    odometry_qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=ODOMETRY_QUEUE_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
    )
    closure_qos = QoSProfile(
        history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )
    reported = True
    try:
        odometry = _subscribe(node, "odometry", on_odometry, odometry_qos,
                              health.callback_for(ODOMETRY))
        closures = _subscribe(node, "loop_closure", on_loop_closure, closure_qos,
                              health.callback_for(LOOP_CLOSURE))
    except UnsupportedEventTypeError:  # pragma: no cover - depends on the middleware
        reported = False
        for sub in list(node.subscriptions):
            node.destroy_subscription(sub)
        odometry = _subscribe(node, "odometry", on_odometry, odometry_qos, None)
        closures = _subscribe(node, "loop_closure", on_loop_closure, closure_qos, None)
        node.get_logger().info("the middleware does not report lost messages; "
                               "odometry loss is estimated from stamp gaps")
    running = lambda: node.context.ok()  # noqa: E731
    return Inputs(odometry, closures,
                  QueueDrain(odometry, node.get_logger(), running, "odometry"),
                  QueueDrain(closures, node.get_logger(), running, "loop_closure"),
                  reported)
