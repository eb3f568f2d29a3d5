"""A replay's inputs: its topics by role, and the odometry runs it puts into the session.

A bag with nothing to replay is refused.
"""

from __future__ import annotations

import logging
from typing import Any

from graph_slam_backend.backend.config import BackendConfig
from graph_slam_backend.bags.replay_params import ReplayTopics
from graph_slam_backend.bags.replay_truth import GROUND_TRUTH_TYPES

__all__ = ["NoInputMessagesError", "OdometryRun", "input_topics", "topics_found"]

#: The bags.replay logger (warnings of a replay come from one logger).
LOG = logging.getLogger("graph_slam_backend.bags.replay")
PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY_TYPES = (PWC, "nav_msgs/msg/Odometry")


class NoInputMessagesError(ValueError):
    """The bag has no message on the odometry topic (an empty bag, or other topics only).

    Attributes
    ----------
    bag
        The bag as given.
    odometry_topic
        The odometry topic looked for.
    found
        The bag's topics: name -> ``(type, messages)``.
    """

    def __init__(self, bag: Any, odometry_topic: str, found: dict[str, tuple[str, int]],
                 damage: str = "") -> None:
        self.bag, self.odometry_topic, self.found = bag, odometry_topic, found
        listed = ", ".join(f"{name} ({msgtype}, {count} messages)"
                           for name, (msgtype, count) in sorted(found.items()))
        what = "is empty" if not any(count for _, count in found.values()) else \
            f"has no message on the odometry topic {odometry_topic!r}"
        text = f"bag {bag} {what}: nothing to replay; topics found: {listed or 'none'}"
        super().__init__(text + (f" ({damage})" if damage else ""))


def topics_found(reader: Any) -> dict[str, tuple[str, int]]:
    """Return the bag's topics: name -> ``(type, messages)``."""
    return {name: (info.msgtype, info.count) for name, info in reader.topics.items()}


def input_topics(reader: Any, topics: ReplayTopics, config: BackendConfig) -> dict:
    """Find the bag's input topics by role (``None``: absent); refuse wrong types.

    Raises
    ------
    NoInputMessagesError
        If the odometry topic is absent or has no message.
    ValueError
        If an input topic has a type its role does not accept.
    """
    infos = reader.topics
    names = {"odometry": topics.find(topics.odometry, infos),
             "loop_closure": topics.find(topics.loop_closure, infos),
             "ground_truth": topics.find(topics.ground_truth, infos)}
    odometry = names["odometry"]
    if odometry is None or infos[odometry].count == 0:
        damage = reader.damage.describe() if reader.damage is not None else ""
        raise NoInputMessagesError(reader.path, topics.odometry, topics_found(reader), damage)
    for role, allowed in (("odometry", ODOMETRY_TYPES), ("loop_closure", (PWC,)),
                          ("ground_truth", GROUND_TRUTH_TYPES)):
        name = names[role]
        if name is not None and infos[name].msgtype not in allowed:
            raise ValueError(
                f"{role.replace('_', ' ')} topic {name!r} has type {infos[name].msgtype}, "
                f"expected one of {', '.join(allowed)}"
            )
    recorded_mode = reader.custom_data.get("mode")
    if recorded_mode in ("2d", "3d") and recorded_mode != config.mode:
        LOG.warning("the bag was made for mode %r but the parameters say mode %r",
                    recorded_mode, config.mode)
    return names


class OdometryRun:
    """Decoded odometry messages waiting to go into the session as one batch."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        """Forget the messages."""
        self.stamps: list[int] = []
        self.frames: list[str | None] = []
        self.children: list[str | None] = []
        self.poses7: list[Any] = []
        self.covariances: list[Any] = []
        self.log_times: list[int] = []

    def add(self, stamp: int, frame: str | None, child: str | None, pose7: Any, cov: Any,
            log_time: int) -> None:
        """Append a decoded message received at ``log_time``."""
        self.stamps.append(stamp)
        self.frames.append(frame)
        self.children.append(child)
        self.poses7.append(pose7)
        self.covariances.append(cov)
        self.log_times.append(log_time)
