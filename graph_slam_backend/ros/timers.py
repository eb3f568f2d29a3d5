"""The node's periodic timers, re-created when their period parameters change (rclpy-free).

Four timers on the steady clock (so ``use_sim_time`` and a paused ``/clock`` do not stop
them): the optimization tick (``optimization_period``), the autosave request
(``autosave_period``, 0 = off), the ``map_to_odom`` republication (``tf_publish_period``,
0 = off) and the ``/diagnostics`` publication (``diagnostics_period``, 0 = off).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from graph_slam_backend.params.config import BackendConfig

__all__ = ["NodeTimers"]


class NodeTimers:
    """Creates the timers on ``node`` and re-creates them when a period changes.

    Parameters
    ----------
    node
        The ``rclpy`` node (``create_timer``, ``destroy_timer``).
    clock
        The steady clock the timers run on.
    optimize, autosave, republish, diagnose
        The callbacks of the four timers.
    """

    def __init__(self, node: Any, clock: Any, optimize: Callable[[], None],
                 autosave: Callable[[], None], republish: Callable[[], None],
                 diagnose: Callable[[], None]) -> None:
        self._node = node
        self._clock = clock
        self._callbacks = (optimize, autosave, republish, diagnose)
        self._timers: list[Any] = []
        self._periods: tuple[float, ...] | None = None

    def stop(self) -> None:
        """Destroy the timers (a managed node's deactivation); :meth:`update` makes new ones."""
        for timer in self._timers:
            self._node.destroy_timer(timer)
        self._timers, self._periods = [], None

    def update(self, config: BackendConfig) -> None:
        """(Re)create the timers if their periods changed since the last call."""
        periods = (config.optimization_period, config.autosave_period,
                   config.tf_publish_period, config.diagnostics_period)
        if periods == self._periods:
            return
        self.stop()
        self._periods = periods
        self._timers = [
            self._node.create_timer(period, callback, clock=self._clock)
            for period, callback in zip(periods, self._callbacks, strict=True) if period > 0.0
        ]
