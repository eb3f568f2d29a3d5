"""Wall times of the back-end's optimizations: count, total, p50, p95 and max.

One optimization's wall time runs from its snapshot (keyframes flushed, graph copied) to
the applied result, so it is what a timer tick costs the node, not the solver alone
(``OptimizationSummary.time_ms``).  The quantiles are over the latest
:data:`WINDOW` runs (a one-hour recording at one tick a second fits in it, a week-long run
keeps bounded memory); the count, total and max are over every run since the start (kept across
a ``~/reset``, as the counters are).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

__all__ = ["WINDOW", "RunTimes"]

#: Runs the quantiles are computed over (the latest ones).
WINDOW = 10_000


class RunTimes:
    """Accumulates optimization wall times (milliseconds).

    Parameters
    ----------
    window
        The latest runs the p50 / p95 are computed over.
    """

    def __init__(self, window: int = WINDOW) -> None:
        self._recent: deque[float] = deque(maxlen=int(window))
        self.count = 0
        self.total_ms = 0.0
        self.max_ms = 0.0
        self.last_ms: float | None = None  # the latest run (None before the first)

    def add(self, ms: float) -> None:
        """Take one run's wall time (ms)."""
        ms = float(ms)
        self._recent.append(ms)
        self.count += 1
        self.total_ms += ms
        self.max_ms = max(self.max_ms, ms)
        self.last_ms = ms

    def as_dict(self) -> dict[str, Any]:
        """Return ``count``, ``total_ms``, ``p50_ms``, ``p95_ms``, ``max_ms`` (None: no run)."""
        recent = np.fromiter(self._recent, dtype=float, count=len(self._recent))
        p50, p95 = (np.percentile(recent, [50.0, 95.0]).tolist() if recent.size
                    else (None, None))
        return {"count": self.count, "total_ms": self.total_ms, "p50_ms": p50,
                "p95_ms": p95, "max_ms": self.max_ms if self.count else None}
