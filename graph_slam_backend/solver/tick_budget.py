"""A wall-time budget for one timer optimization, as a solver iteration callback.

The node's timer optimizes while odometry and closures keep arriving; a tick that keeps
iterating until convergence costs more as the map grows.  :class:`TimeBudget` stops the
solver after the iteration whose successor would end past the budget (predicted from the
longest iteration so far), so at least one iteration always runs; the next tick goes on from
that estimate, and the back-end refines to convergence when a tick finds nothing new
(:mod:`graph_slam_backend.backend.optimization.cycle`).  The clock starts when the budget is made:
at the snapshot, so the copy of the graph counts.
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["TimeBudget"]


class TimeBudget:
    """``SolverConfig.callback`` that asks the solver to stop before ``seconds`` run out.

    Parameters
    ----------
    seconds
        The budget (s, positive; ``inf`` never stops).
    clock
        Monotonic seconds (:func:`time.perf_counter`).
    """

    def __init__(self, seconds: float, clock=time.perf_counter) -> None:
        self.seconds = float(seconds)
        self._clock = clock
        self._start = clock()
        self._last = self._start
        self._longest = 0.0
        self.exhausted = False

    def __call__(self, iteration: int, chi2: float, poses: np.ndarray) -> bool:
        """Take the end of ``iteration``; return whether to stop before the next one."""
        now = self._clock()
        self._longest = max(self._longest, now - self._last)
        self._last = now
        if math.isinf(self.seconds):
            return False
        self.exhausted = now - self._start + self._longest > self.seconds
        return self.exhausted
