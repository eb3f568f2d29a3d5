"""QoS profiles of recorded topics (``rosbags.interfaces.Qos``) and their v9 metadata form."""

from __future__ import annotations

from typing import Any

__all__ = ["DEFAULT_QOS", "LATCHED_QOS", "make_qos", "qos_to_dict"]

# rmw's RMW_DURATION_INFINITE {9223372036 s, 854775807 ns}, what rosbag2 Jazzy records.
_INFINITE = (9223372036, 854775807)


def make_qos(
    reliability: str = "reliable",
    durability: str = "volatile",
    depth: int = 10,
    history: str = "keep_last",
) -> Any:
    """Make a ``rosbags.interfaces.Qos`` with unspecified (infinite) deadline/lifespan/lease.

    Parameters
    ----------
    reliability
        ``'reliable'`` or ``'best_effort'``.
    durability
        ``'volatile'`` or ``'transient_local'``.
    depth
        History depth.
    history
        ``'keep_last'`` or ``'keep_all'``.

    Returns
    -------
    rosbags.interfaces.Qos
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    inf = QosTime(*_INFINITE)
    return Qos(
        QosHistory[history.upper()],
        int(depth),
        QosReliability[reliability.upper()],
        QosDurability[durability.upper()],
        inf,
        inf,
        QosLiveliness.AUTOMATIC,
        inf,
        False,
    )


#: Reliable, volatile, keep last 10: what a usual publisher offers.
DEFAULT_QOS = make_qos()
#: Reliable, transient local, keep last 1: a latched topic (e.g. ``optimized_path``).
LATCHED_QOS = make_qos(durability="transient_local", depth=1)


def qos_to_dict(qos: Any) -> dict[str, Any]:
    """Convert a QoS profile to plain values (the v9 ``metadata.yaml`` spelling).

    Parameters
    ----------
    qos
        A ``rosbags.interfaces.Qos``.

    Returns
    -------
    dict
        ``history``, ``depth``, ``reliability``, ``durability``, ``deadline``, ``lifespan``,
        ``liveliness``, ``liveliness_lease_duration`` and ``avoid_ros_namespace_conventions``.
    """
    return {
        "history": qos.history.name.lower(),
        "depth": int(qos.depth),
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "deadline": {"sec": qos.deadline.sec, "nsec": qos.deadline.nsec},
        "lifespan": {"sec": qos.lifespan.sec, "nsec": qos.lifespan.nsec},
        "liveliness": qos.liveliness.name.lower(),
        "liveliness_lease_duration": {
            "sec": qos.liveliness_lease_duration.sec,
            "nsec": qos.liveliness_lease_duration.nsec,
        },
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }
