"""Watching the node's inputs: lost messages and silent odometry (rclpy-free).

* The middleware's *message lost* event (:meth:`InputHealth.message_lost`, the
  subscriptions' ``SubscriptionEventCallbacks(message_lost=...)``) is counted by the session
  (``<odometry|closures>_lost_middleware``).  Samples that a reliable keep-last queue
  overwrites are not reported by DDS, so the session also counts gaps in the odometry
  stamps (``odometry_stamp_gaps``, ``odometry_missing_estimate``).
* :meth:`InputHealth.check`, on a timer, logs a warning when those counters grew (at most
  once per :data:`LOSS_LOG_PERIOD_S`, with the totals), and when no odometry arrived for
  ``odometry_timeout`` seconds after the first message (once per silence and then at most
  once per :data:`SILENCE_LOG_PERIOD_S`; 0 disables it); ``odometry_timeouts`` counts the
  silences.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from graph_slam_backend.session.driver import Session

__all__ = ["LOSS_COUNTERS", "LOSS_LOG_PERIOD_S", "SILENCE_LOG_PERIOD_S", "InputHealth"]

#: The session's counters of messages that never reached it.
LOSS_COUNTERS = ("odometry_lost_middleware", "odometry_missing_estimate",
                 "closures_lost_middleware")
#: Lost messages are logged at most once per this many seconds.
LOSS_LOG_PERIOD_S = 10.0
#: A continuing odometry silence is logged again at most once per this many seconds.
SILENCE_LOG_PERIOD_S = 30.0


class InputHealth:
    """Counts lost messages and watches for silent odometry (see the module docstring).

    Parameters
    ----------
    session, lock
        The driver and the lock that guards it.
    logger
        The node's logger (``warning``, ``info``).
    odometry_timeout
        The current ``odometry_timeout`` parameter (seconds, 0 = off).
    last_odometry
        ``clock()`` at the latest odometry callback, ``None`` before the first one.
    clock
        Monotonic seconds.
    """

    def __init__(self, session: Session, lock: threading.Lock, logger: Any,
                 odometry_timeout: Callable[[], float],
                 last_odometry: Callable[[], float | None],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._session = session
        self._lock = lock
        self._logger = logger
        self._timeout = odometry_timeout
        self._last_odometry = last_odometry
        self._clock = clock
        self._logged_loss = dict.fromkeys(LOSS_COUNTERS, 0)
        self._loss_logged_at: float | None = None
        self._silence_logged_at: float | None = None
        self.timeouts = 0

    def message_lost(self, role: str, info: Any) -> None:
        """Count the middleware's message-lost event for ``role`` (``info.total_count_change``)."""
        count = int(getattr(info, "total_count_change", 0) or 0)
        if count > 0:
            with self._lock:
                self._session.messages_lost(role, count)

    def callback_for(self, role: str) -> Callable[[Any], None]:
        """Return the ``message_lost`` event callback of the ``role`` subscription."""
        return lambda info: self.message_lost(role, info)

    def check(self) -> None:
        """Log what was lost since the last message, and a silent odometry (a timer)."""
        now = self._clock()
        self._check_loss(now)
        self._check_silence(now)

    def _check_loss(self, now: float) -> None:
        if self._loss_logged_at is not None and now - self._loss_logged_at < LOSS_LOG_PERIOD_S:
            return
        with self._lock:
            counters = self._session.counters()
        totals = {name: int(counters.get(name, 0)) for name in LOSS_COUNTERS}
        new = {name: totals[name] - self._logged_loss[name] for name in LOSS_COUNTERS}
        if not any(v > 0 for v in new.values()):
            return
        self._logged_loss, self._loss_logged_at = totals, now
        self._logger.warning(
            "inputs: messages lost before they reached the back-end since the last report: "
            + ", ".join(f"{name} +{new[name]} (total {totals[name]})" for name in LOSS_COUNTERS
                        if new[name])
            + "; subscribe with a deeper queue (qos_overrides) or slow the front-end down"
        )

    def _check_silence(self, now: float) -> None:
        timeout, last = self._timeout(), self._last_odometry()
        if timeout <= 0.0 or last is None or now - last < timeout:
            if self._silence_logged_at is not None and last is not None:
                self._logger.info(f"odometry: messages arrive again ({now - last:.1f} s ago)")
            self._silence_logged_at = None
            return
        if self._silence_logged_at is None:
            self.timeouts += 1
        elif now - self._silence_logged_at < SILENCE_LOG_PERIOD_S:
            return
        self._silence_logged_at = now
        self._logger.warning(
            f"odometry: no message for {now - last:.1f} s (odometry_timeout {timeout:g} s); "
            "the graph does not grow and closures wait"
        )

    def stats(self) -> dict[str, Any]:
        """``odometry_timeouts`` and ``odometry_silent_s`` (since the last message, or null)."""
        last = self._last_odometry()
        return {"odometry_timeouts": self.timeouts,
                "odometry_silent_s": None if last is None else self._clock() - last}
