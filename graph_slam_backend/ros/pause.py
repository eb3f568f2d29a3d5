"""The node's pause: ``~/pause`` and ``~/resume`` (rclpy-free).

While paused, every input message is counted and set aside
(:meth:`~graph_slam_backend.session.driver.Session.set_aside`: ``odometry_paused``,
``closures_paused``), never given to the back-end: the graph, the odometry history and the
queued closures stay as they were, the timers keep running (nothing new to optimize) and
the outputs keep the current estimate (``map_to_odom`` and ``/tf`` republished, the latched
path and markers as they are; ``corrected_pose`` goes with accepted odometry, so none while
paused).  ``~/resume`` lets the next messages in; the first odometry message after it is
chained to the last one taken, its ``delta`` covariance scaled for the steps set aside
(:meth:`Session.odometry <graph_slam_backend.session.driver.Session.odometry>`), and a
pause longer than ``max_stamp_jump`` is held and confirmed as any stamp jump, then taken as
a gap.  Both calls are idempotent: pausing a paused node or resuming a running one
succeeds and says so.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["PauseGate"]


class PauseGate:
    """Whether the node is paused, since when, and what the pause set aside.

    Parameters
    ----------
    clock
        Monotonic seconds.

    Attributes
    ----------
    paused
        Whether inputs are set aside now.
    pauses
        How many times the node was paused (calls that found it paused do not count).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.paused = False
        self.pauses = 0
        self._since: float | None = None
        self._aside_at_pause = (0, 0)

    def paused_s(self) -> float | None:
        """Seconds since the pause began, ``None`` while not paused."""
        return None if self._since is None else self._clock() - self._since

    def pause(self, counters: Mapping[str, Any], keyframes: int) -> str:
        """Pause (``counters``: the session's, ``keyframes``: the graph's size); the reply."""
        if self.paused:
            return (f"already paused for {self.paused_s():.1f} s: inputs are counted, not "
                    "added; call ~/resume to go on")
        self.paused, self.pauses, self._since = True, self.pauses + 1, self._clock()
        self._aside_at_pause = _aside(counters)
        return (f"paused: inputs are counted (odometry_paused, closures_paused) but not added "
                f"to the graph; its {keyframes} keyframes and the outputs stay; call "
                "~/resume to go on")

    def resume(self, counters: Mapping[str, Any]) -> str:
        """Resume (``counters``: the session's); the reply names what the pause set aside."""
        if not self.paused:
            return "not paused: inputs are being added"
        odometry, closures = (now - then for now, then in
                              zip(_aside(counters), self._aside_at_pause, strict=True))
        took = self.paused_s()
        self.paused, self._since = False, None
        return (f"resumed after {took:.1f} s: {odometry} odometry and {closures} loop closure "
                "message(s) arrived while paused and were not added; the next ones are")

    def stats(self) -> dict[str, Any]:
        """``paused``, ``paused_s`` (null while running) and ``pauses``, for ``~/stats``."""
        return {"paused": self.paused, "paused_s": self.paused_s(), "pauses": self.pauses}


def _aside(counters: Mapping[str, Any]) -> tuple[int, int]:
    return int(counters.get("odometry_paused", 0)), int(counters.get("closures_paused", 0))
