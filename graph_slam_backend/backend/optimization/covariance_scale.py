"""How overconfident the stream's covariances are, measured at the optimum it keeps.

Front-ends often state covariances smaller than their errors (a constant covariance, a scan
matcher's Hessian).  Every edge's chi2 is then larger by one factor ``v``, and whatever is
judged in standard deviations of those covariances turns against true closures: the
consistency gate (``loop_closure_max_error``) and, first, the robust kernels (DCS gives a
closure whose chi2 is far above ``phi`` a weight near zero, and a closure the kernel leaves
off is rejected after all).  With sigmas stated at half the errors, the streams of
``bench/bench_recall.py`` lost up to 7 of 561 true closures and ended at 1.2x the optimum's
ATE (``bench/README.md``, "Overconfident covariances").

The back-end measures ``v`` on the graph it keeps: the plain chi2 of every edge at the
applied estimate over the residual degrees of freedom ``nu = (E - N + 1) d``.  Only what
chance does not explain counts: the level is ``chi2 / (nu + 3 sqrt(2 nu))`` (a correct
stream exceeds 1 there about once in 700), and only what persists: the least of the last
:data:`PERSIST` measures raises it, the largest lowers it (a timer tick's estimate after a
long loop can stand far above the optimum for a tick: 1.75 times its chi2 on the 100k city
walk).  It is rounded down to a power of ``sqrt(2)`` with a 20 % margin before it falls
back (so the kernels' weights do not move at every tick), at most
:data:`MAX_VARIANCE_SCALE`, never below 1: nothing is judged more strictly than the
stated covariances say, and a stream whose covariances fit is judged exactly as without
this.  With fewer than :data:`MIN_DOF` degrees of freedom (the first few closures) it stays
1.  The gate then judges distances against ``loop_closure_max_error * sqrt(v)`` and the
kernels take the squared errors over ``v`` (:meth:`CovarianceScale.kernels`); the
rejections' log lines name the scale, each change is logged (a warning when it rises) and
counted (``covariance_scale_changes``).  ``loop_closure_covariance_scale: stated`` turns it
off (``v`` = 1).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from collections.abc import Callable

from graph_slam_backend.backend.counters import LOG, Counters
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.residuals import chi2

__all__ = ["MAX_VARIANCE_SCALE", "MIN_DOF", "PERSIST", "CovarianceScale"]

#: Fewest residual degrees of freedom the scale is measured on.
MIN_DOF = 30
#: Measures in a row a change of level must hold for.
PERSIST = 3
#: The largest variance scale taken (covariances 10x overconfident in sigma).
MAX_VARIANCE_SCALE = 100.0
#: The measured level must fall this far below the level taken before it is lowered.
_FALL_MARGIN = 1.2
_STEP = math.sqrt(2.0)


class CovarianceScale:
    """The variance scale ``v`` the gate and the kernels judge with (see the module doc)."""

    def __init__(self, counters: Counters) -> None:
        self._counters = counters
        self.enabled = True  # loop_closure_covariance_scale 'auto' (else 'stated': v is 1)
        self._variance = 1.0  # v: 1 or a power of sqrt(2)
        self.measured = math.nan  # chi2 / nu at the last measure
        self._levels: deque[float] = deque(maxlen=PERSIST)

    @property
    def variance(self) -> float:
        """``v``, the factor on the stated covariances (1 when not enabled)."""
        return self._variance if self.enabled else 1.0

    @property
    def sigma(self) -> float:
        """``sqrt(v)``: the factor on distances in standard deviations."""
        return math.sqrt(self.variance)

    def update(self, graph: PoseGraph, held: Callable[[], float | None] | None = None
               ) -> None:
        """Measure the scale at ``graph``'s estimate; take a new level if it moved.

        ``held``: returns ``chi2(graph)`` from values kept elsewhere, or ``None`` when it
        cannot (then it is computed here).
        """
        d = graph.tangent_size
        nu = (graph.num_edges - graph.num_poses + 1) * d
        if not self.enabled or nu < MIN_DOF:
            return
        total = held() if held is not None else None
        total = chi2(graph) if total is None else total
        self.measured = total / nu
        self._levels.append(total / (nu + 3.0 * math.sqrt(2.0 * nu)))
        if len(self._levels) < PERSIST:
            return
        low, high = min(self._levels), max(self._levels)
        taken = self._variance
        if low >= taken * _STEP:
            taken = min(_STEP ** math.floor(math.log(low, _STEP) + 1e-9), MAX_VARIANCE_SCALE)
        elif taken > 1.0 and high < taken / _FALL_MARGIN:
            taken = max(_STEP ** math.floor(math.log(max(high, 1.0), _STEP) + 1e-9), 1.0)
        if taken == self._variance:
            return
        LOG.log(logging.WARNING if taken > self._variance else logging.INFO,
                "covariance scale %.3g (chi2 %.6g over %d degrees of freedom at the optimum): "
                "the consistency gate and the robust kernels judge with the stated "
                "covariances x %.3g (loop_closure_max_error x %.3g)",
                taken, total, nu, taken, math.sqrt(taken))
        self._counters.count("covariance_scale_changes")
        self._variance = taken

    def kernels(self, kernels: RobustKernels) -> RobustKernels:
        """Return ``kernels`` judging squared errors over ``v`` (widths scaled to match)."""
        if self.variance == 1.0:
            return kernels
        return RobustKernels(odometry=self._scaled(kernels.odometry),
                             loop_closure=self._scaled(kernels.loop_closure))

    def _scaled(self, kernel: RobustKernel) -> RobustKernel:
        # DCS's phi is in units of the squared error, Huber's and Cauchy's widths in its root
        factor = self.variance if kernel.name == "dcs" else self.sigma
        return dataclasses.replace(kernel, width=kernel.width * factor)
