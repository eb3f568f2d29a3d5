r"""The node's ``/diagnostics``: one status per input and one for the optimizer (rclpy-free).

Every ``diagnostics_period`` seconds the node publishes a ``diagnostic_msgs/
DiagnosticArray`` with three ``DiagnosticStatus`` entries named ``<node name>: odometry``,
``<node name>: loop_closure`` and ``<node name>: optimizer`` (``hardware_id``: the node's
full name), built by :class:`DiagnosticsReport` from the node's ``~/stats`` (the session's
counters, input health, run times, the pause) and the latest optimization.  Rates and the
counts "in the window" are over the last :data:`WINDOW_S` seconds (at least one period).

Levels (the first rule that holds, top down):

==============  =========  ===============================================================
status          level      when
==============  =========  ===============================================================
odometry        ERROR      no message for ``odometry_error_timeout`` s (after the first;
                           0: never), or messages arrived in the window and every one was
                           rejected
\               WARN       no message yet; no message for ``odometry_timeout`` s (0:
                           never); a message rejected in the window (any reason); messages
                           lost in the window (middleware, stamp gaps)
\               OK         otherwise
loop_closure    WARN       in the window at least :data:`MIN_REJECTED_CLOSURES` closures
                           were rejected and more than :data:`REJECTED_FRACTION` of those
                           decided; closures lost in the window (middleware)
\               OK         otherwise (a closure waiting for its odometry is no fault)
optimizer       ERROR      the latest optimization failed (``failed``, ``invalid``,
                           ``diverged``: the estimate was kept)
\               WARN       paused (``~/pause``); the latest run took longer than its
                           budget: ``optimization_time_budget``, or ``optimization_period``
                           when the budget is ``.inf`` (the timer's ticks fall behind)
\               OK         otherwise
==============  =========  ===============================================================

Every status also says whether the node is paused (``paused``) and, for the inputs, how
many messages the pause set aside.  Values are strings, as the message has them; numbers
in plain decimal, so that Foxglove's Plot panel reads them (``chi2``, ``tick_ms``).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ERROR", "MIN_REJECTED_CLOSURES", "OK", "REJECTED_FRACTION", "WARN", "WINDOW_S",
           "DiagnosticsReport", "Limits", "Status", "to_message"]

#: ``DiagnosticStatus`` levels.
OK, WARN, ERROR = 0, 1, 2
#: Rates and "in the window" counts are over this many seconds (at least one period).
WINDOW_S = 10.0
#: Loop closures: WARN when at least this many were rejected in the window ...
MIN_REJECTED_CLOSURES = 3
#: ... and they were more than this fraction of the closures decided there.
REJECTED_FRACTION = 0.5
#: Optimization statuses that mean the run's result was refused (the estimate kept).
FAILED_STATUSES = frozenset({"failed", "invalid", "diverged"})


@dataclass(frozen=True)
class Status:
    """One ``DiagnosticStatus``: ``level`` (:data:`OK` ...), a message and key/values."""

    name: str
    level: int
    message: str
    values: list[tuple[str, str]] = field(default_factory=list)


@dataclass(frozen=True)
class Limits:
    """The parameters the levels are judged by (seconds)."""

    odometry_timeout: float
    odometry_error_timeout: float
    optimization_period: float
    optimization_time_budget: float

    @classmethod
    def from_config(cls, config: Any) -> Limits:
        """Read them from a :class:`~graph_slam_backend.params.config.BackendConfig`."""
        return cls(config.odometry_timeout, config.odometry_error_timeout,
                   config.optimization_period, config.optimization_time_budget)

    @property
    def tick_budget_ms(self) -> float:
        """What one optimization run may take (ms)."""
        budget = self.optimization_time_budget
        return 1e3 * (budget if math.isfinite(budget) else self.optimization_period)


def text(value: Any) -> str:
    """Return a value as the message carries it: plain decimal numbers, ``None`` as ``n/a``."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6f}".rstrip("0").rstrip(".") if math.isfinite(value) else str(value)
    return str(value)


class DiagnosticsReport:
    """Builds the three statuses from successive ``~/stats`` snapshots.

    Parameters
    ----------
    node_name
        Prefix of the status names (the node's name).
    clock
        Monotonic seconds (the window).
    """

    def __init__(self, node_name: str, clock: Callable[[], float] = time.monotonic) -> None:
        self._prefix = f"{node_name}: "
        self._clock = clock
        self._history: deque[tuple[float, Mapping[str, Any]]] = deque()

    def statuses(self, stats: Mapping[str, Any], limits: Limits) -> list[Status]:
        """Return the odometry, loop closure and optimizer statuses for a ``stats`` snapshot.

        ``stats``: :meth:`NodeCore.stats <graph_slam_backend.ros.node_core.NodeCore.stats>`
        (with ``last_optimization`` and the pause's ``paused``).
        """
        now = self._clock()
        self._history.append((now, stats))
        while len(self._history) > 2 and now - self._history[1][0] >= WINDOW_S:
            self._history.popleft()
        then, old = self._history[0]
        window = Window(stats, old, now - then)
        return [self._odometry(window, limits), self._closures(window),
                self._optimizer(stats, limits)]

    # ------------------------------------------------------------------ inputs
    def _odometry(self, w: Window, limits: Limits) -> Status:
        s = w.stats
        silent = s.get("odometry_silent_s")
        received, rejected = w.delta("odometry_received"), w.rejected("odometry")
        lost = w.delta("odometry_lost_middleware") + w.delta("odometry_missing_estimate")
        error_after, warn_after = limits.odometry_error_timeout, limits.odometry_timeout
        if silent is not None and error_after > 0.0 and silent >= error_after:
            level, message = ERROR, f"no message for {silent:.1f} s"
        elif received > 0 and rejected >= received and w.delta("odometry_accepted") == 0:
            level, message = ERROR, f"all {received} messages of the last {w.span:.0f} s rejected"
        elif silent is None:
            level, message = WARN, "no message received yet"
        elif warn_after > 0.0 and silent >= warn_after:
            level, message = WARN, f"no message for {silent:.1f} s"
        elif rejected or lost:
            level, message = WARN, (f"{rejected} rejected, {lost} lost in the last "
                                    f"{w.span:.0f} s")
        else:
            level, message = OK, f"{w.rate('odometry_received'):.1f} Hz"
        values = [("rate_hz", w.rate("odometry_received")), ("silent_s", silent),
                  ("received", s.get("odometry_received")),
                  ("accepted", s.get("odometry_accepted")),
                  ("rejected_in_window", rejected), ("lost_in_window", lost),
                  ("held", s.get("odometry_held", 0)), ("keyframes", s.get("keyframes")),
                  ("lost_middleware", s.get("odometry_lost_middleware")),
                  ("stamp_gaps", s.get("odometry_stamp_gaps")),
                  ("missing_estimate", s.get("odometry_missing_estimate")),
                  ("timeouts", s.get("odometry_timeouts")),
                  ("message_type", s.get("odometry_message_type")),
                  ("publishers", s.get("odometry_publishers")),
                  ("paused_messages", s.get("odometry_paused", 0))]
        values += _rejections(s, "odometry_rejected_")
        return self._status("odometry", level, message, values, s)

    def _closures(self, w: Window) -> Status:
        s = w.stats
        rejected, accepted = w.rejected("closures"), w.delta("closures_accepted")
        lost = w.delta("closures_lost_middleware")
        decided = rejected + accepted
        if rejected >= MIN_REJECTED_CLOSURES and rejected > REJECTED_FRACTION * decided:
            level, message = WARN, (f"{rejected} of {decided} closures rejected in the last "
                                    f"{w.span:.0f} s")
        elif lost:
            level, message = WARN, f"{lost} lost in the last {w.span:.0f} s"
        else:
            level, message = OK, (f"{s.get('closures_accepted', 0)} accepted, "
                                  f"{_total_rejected(s, 'closures_rejected_')} rejected")
        values = [("rate_hz", w.rate("closures_received")),
                  ("received", s.get("closures_received")),
                  ("accepted", s.get("closures_accepted")),
                  ("rejected", _total_rejected(s, "closures_rejected_")),
                  ("accepted_in_window", accepted), ("rejected_in_window", rejected),
                  ("lost_in_window", lost), ("pending", s.get("pending_closures")),
                  ("lost_middleware", s.get("closures_lost_middleware")),
                  ("readmitted", s.get("closures_readmitted", 0)),
                  ("paused_messages", s.get("closures_paused", 0))]
        values += _rejections(s, "closures_rejected_")
        return self._status("loop_closure", level, message, values, s)

    # ------------------------------------------------------------------ optimizer
    def _optimizer(self, s: Mapping[str, Any], limits: Limits) -> Status:
        last = s.get("last_optimization") or {}
        runs = s.get("optimization_run_ms") or {}
        tick_ms, budget_ms = s.get("optimization_last_ms"), limits.tick_budget_ms
        status = last.get("status")
        if status in FAILED_STATUSES:
            level, message = ERROR, (f"the latest optimization {status}: the estimate was "
                                     f"kept ({last.get('message', '')})")
        elif s.get("paused"):
            level, message = WARN, (f"paused for {s.get('paused_s') or 0.0:.1f} s: inputs "
                                    "are counted, not added (~/resume)")
        elif tick_ms is not None and tick_ms > budget_ms:
            level, message = WARN, (f"the latest run took {tick_ms:.0f} ms, over its budget of "
                                    f"{budget_ms:.0f} ms")
        else:
            level, message = OK, (f"{s.get('keyframes')} keyframes, {s.get('edges')} edges"
                                  + (f"; chi2 {last['chi2_final']:.6g}" if last else ""))
        values = [("chi2", last.get("chi2_final")), ("chi2_initial", last.get("chi2_initial")),
                  ("iterations", last.get("iterations")), ("last_status", status),
                  ("tick_ms", tick_ms), ("tick_budget_ms", budget_ms),
                  ("tick_p50_ms", runs.get("p50_ms")), ("tick_p95_ms", runs.get("p95_ms")),
                  ("tick_max_ms", runs.get("max_ms")), ("optimizations", s.get("optimizations")),
                  ("optimizations_failed", s.get("optimizations_failed")),
                  ("keyframes", s.get("keyframes")), ("edges", s.get("edges")),
                  ("pending_closures", s.get("pending_closures")),
                  ("needs_optimization", s.get("needs_optimization")),
                  ("paused_s", s.get("paused_s"))]
        return self._status("optimizer", level, message, values, s)

    def _status(self, name: str, level: int, message: str, values: list[tuple[str, Any]],
                stats: Mapping[str, Any]) -> Status:
        paused = bool(stats.get("paused"))
        if paused and name != "optimizer":
            message = f"paused (messages counted, not added); {message}"
        values = [("paused", paused), *values]
        return Status(self._prefix + name, level, message,
                      [(key, text(value)) for key, value in values])


@dataclass(frozen=True)
class Window:
    """Counter changes between an older snapshot and ``stats``, ``span`` seconds apart."""

    stats: Mapping[str, Any]
    old: Mapping[str, Any]
    span: float

    def delta(self, name: str) -> int:
        return int(self.stats.get(name) or 0) - int(self.old.get(name) or 0)

    def rate(self, name: str) -> float:
        return self.delta(name) / self.span if self.span > 0.0 else 0.0

    def rejected(self, role: str) -> int:
        prefix = f"{role}_rejected_"
        return _total_rejected(self.stats, prefix) - _total_rejected(self.old, prefix)


def _total_rejected(stats: Mapping[str, Any], prefix: str) -> int:
    return sum(int(v) for k, v in stats.items() if k.startswith(prefix) and isinstance(v, int))


def _rejections(stats: Mapping[str, Any], prefix: str) -> list[tuple[str, Any]]:
    """``rejected_<reason>`` of every reason that happened (sorted)."""
    return [(f"rejected_{k[len(prefix):]}", v) for k, v in sorted(stats.items())
            if k.startswith(prefix) and isinstance(v, int) and v]


def to_message(statuses: list[Status], stamp_ns: int, hardware_id: str, array_type: type,
               status_type: type, key_value_type: type) -> Any:
    """Return a ``DiagnosticArray`` of ``statuses`` stamped ``stamp_ns``.

    The message classes are passed in, so that this module imports no message package.
    """
    msg = array_type()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    for s in statuses:
        msg.status.append(status_type(
            level=bytes([s.level]), name=s.name, message=s.message, hardware_id=hardware_id,
            values=[key_value_type(key=k, value=v) for k, v in s.values]))
    return msg
