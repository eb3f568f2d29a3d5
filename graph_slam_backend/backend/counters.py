"""The back-end's counters and its logger.

Every module of the back-end logs through :data:`LOG`, the logger named after the facade
(``graph_slam_backend.backend.facade``), so log configuration and filters written for the
back-end before it was split into modules keep applying to all of its messages.
"""

from __future__ import annotations

import logging
from typing import Any

__all__ = ["DEFAULT_COUNTERS", "LOG", "Counters", "WarnOnce"]

LOG = logging.getLogger("graph_slam_backend.backend.facade")

#: Counters present from the start (so summaries show them at 0); rejections add
#: ``odometry_rejected_<reason>`` / ``closures_rejected_<reason>`` when they first happen.
DEFAULT_COUNTERS = (
    "odometry_received", "odometry_accepted", "keyframes", "closures_received",
    "closures_accepted", "closures_queued", "closures_dropped_on_reset", "optimizations",
    "optimizations_failed", "odometry_default_covariance", "closures_default_covariance",
    "closures_rejected_inconsistent",
)


class Counters:
    """Named event counts of one back-end (kept across :meth:`Backend.reset`).

    ``values`` is the live dictionary: the per-message path increments its entries
    directly; :meth:`count` also creates a missing one.
    """

    def __init__(self) -> None:
        self.values: dict[str, int] = dict.fromkeys(DEFAULT_COUNTERS, 0)

    def count(self, name: str, amount: int = 1) -> None:
        """Add ``amount`` to counter ``name`` (created at 0 if missing)."""
        self.values[name] = self.values.get(name, 0) + amount

    def copy(self) -> dict[str, int]:
        """Return the counters as a new dictionary."""
        return dict(self.values)

    def restore(self, saved: dict[str, Any]) -> None:
        """Take saved counter values (others keep theirs)."""
        self.values.update({k: int(v) for k, v in saved.items()})


class WarnOnce:
    """Log a warning the first time its key comes up (per instance)."""

    def __init__(self) -> None:
        self._seen: set[str] = set()

    def __call__(self, key: str, message: str, *args: Any) -> None:
        """Log ``message % args`` at WARNING unless ``key`` was warned about already."""
        if key not in self._seen:
            self._seen.add(key)
            LOG.warning(message, *args)
