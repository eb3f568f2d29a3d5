"""What is on the node's input topics: message types and QoS of the publishers (rclpy-free).

A publisher that cannot reach a subscription is silent on both sides; this module says why,
in the node's log:

* :meth:`TopicCheck.incompatible_qos`, the subscriptions' ``incompatible_qos`` event: a
  warning naming the topic, the policy, the subscription's QoS and each publisher's QoS,
  and what to change (``qos_overrides``);
* :meth:`TopicCheck.wrong_types`, on the node's 1 s timer: a warning for each publisher on
  an input topic whose message type is not the one subscribed (once per publisher and
  type while it stays);
* :func:`detect_odometry_type`: for ``odometry_message_type: auto``, the supported type the
  publishers on the odometry topic use.

Endpoint information comes from ``node.get_publishers_info_by_topic`` (name, namespace,
type, QoS); QoS objects are read by their policies' enum names, so no rclpy import here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from msg_adapters import ODOMETRY_TYPE, POSE_WITH_COVARIANCE_TYPE

__all__ = [
    "ODOMETRY_TYPES",
    "POSE_WITH_COVARIANCE_TYPE",
    "TopicCheck",
    "describe_qos",
    "detect_odometry_type",
    "incompatibility",
]

#: ``odometry_message_type`` -> the ROS type name it subscribes.
ODOMETRY_TYPES = {
    "pose_with_covariance": POSE_WITH_COVARIANCE_TYPE,
    "odometry": ODOMETRY_TYPE,
}


#: ``rmw_qos_policy_kind_t`` values of the policies an incompatibility names.
_POLICY_KINDS = {2: "durability", 4: "deadline", 8: "liveliness", 16: "reliability",
                 32: "history", 128: "depth", 256: "liveliness_lease_duration"}


def _policy(value: Any) -> str:
    name = getattr(value, "name", str(value))
    return name.lower().removeprefix("rmw_qos_policy_")


def describe_qos(qos: Any) -> str:
    """``'reliable, volatile, keep_last 5'`` (history left out when the middleware hides it)."""
    parts = [_policy(qos.reliability), _policy(qos.durability)]
    history = _policy(qos.history)
    if history == "keep_last" and int(getattr(qos, "depth", 0) or 0) > 0:
        parts.append(f"keep_last {qos.depth}")
    elif history == "keep_all":
        parts.append("keep_all")
    return ", ".join(parts)


def incompatibility(offered: Any, requested: Any) -> str | None:
    """Return the policy that keeps a publisher (``offered``) from a subscription, or ``None``.

    Checks the two that differ in practice: a reliable subscription does not take a best
    effort publisher, a transient local one does not take a volatile publisher.
    """
    if _policy(requested.reliability) == "reliable" and _policy(offered.reliability) == (
            "best_effort"):
        return "reliability"
    if _policy(requested.durability) == "transient_local" and _policy(offered.durability) == (
            "volatile"):
        return "durability"
    return None


def detect_odometry_type(types: Iterable[str]) -> str | None:
    """Return the ``odometry_message_type`` of the publishers' ``types`` if only one fits."""
    present = set(types)
    found = {name for name, full in ODOMETRY_TYPES.items() if full in present}
    return found.pop() if len(found) == 1 else None


def _endpoint(info: Any) -> str:
    namespace, name = str(info.node_namespace).rstrip("/"), str(info.node_name)
    if "_UNKNOWN_" in name:  # the participant is known, its nodes not yet
        return "a node not discovered yet"
    return f"{namespace}/{name}"


class TopicCheck:
    """Warns about publishers that cannot reach the node's input subscriptions.

    Parameters
    ----------
    publishers_of
        ``node.get_publishers_info_by_topic`` (a fully qualified topic name -> endpoint infos).
    logger
        The node's logger (``warning``).
    """

    def __init__(self, publishers_of: Callable[[str], list[Any]], logger: Any) -> None:
        self._publishers_of = publishers_of
        self._logger = logger
        self._wrong: dict[str, set[tuple[str, str]]] = {}  # topic -> (publisher, type) warned
        self.incompatible_qos_events = 0

    def incompatible_qos(self, topic: str, subscription_qos: Any, event: Any) -> None:
        """Handle the ``incompatible_qos`` event of the subscription to ``topic``."""
        self.incompatible_qos_events += 1
        kind = getattr(event, "last_policy_kind", None)
        policy = _POLICY_KINDS.get(kind, "unknown") if isinstance(kind, int) and not hasattr(
            kind, "name") else _policy(kind)
        blocked = [
            f"{_endpoint(info)} offers {describe_qos(info.qos_profile)}"
            for info in self._publishers_of(topic)
            if incompatibility(info.qos_profile, subscription_qos) is not None
        ]
        self._logger.warning(
            f"{topic}: a publisher's QoS is incompatible with this subscription (policy "
            f"{policy}); no message of it is received. Subscription: "
            f"{describe_qos(subscription_qos)}; publishers: "
            f"{'; '.join(blocked) or 'not in the graph yet'}. Publish with a compatible QoS, "
            f"or set the parameter qos_overrides.{topic}.subscription.{policy} for this node"
        )

    def wrong_types(self, topic: str, expected: str) -> int:
        """Warn about each new publisher on ``topic`` whose type is not ``expected``.

        Returns how many such publishers are on the topic now.  A publisher that leaves and
        comes back is warned about again.
        """
        now = {(_endpoint(info), str(info.topic_type)) for info in self._publishers_of(topic)
               if str(info.topic_type) != expected}
        for endpoint, type_name in sorted(now - self._wrong.get(topic, set())):
            self._logger.warning(
                f"{topic}: publisher {endpoint} sends {type_name}, but this node subscribes "
                f"{expected} there: none of its messages is received"
                + (" (set odometry_message_type to choose the odometry type)"
                   if expected in ODOMETRY_TYPES.values() else "")
            )
        self._wrong[topic] = now
        return len(now)
