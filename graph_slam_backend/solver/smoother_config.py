"""Settings and reports of :class:`~graph_slam_backend.solver.incremental.IncrementalSmoother`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.tree_arrays import TreeStats

__all__ = ["CLIMB_FRACTIONS", "CLIMB_TOLERANCE", "SmootherConfig", "UpdateReport"]

CLIMB_FRACTIONS = (0.1, 0.0)
"""Fractions of ``relinearize_threshold`` of the rounds that stop an update's climb."""
CLIMB_TOLERANCE = 1e-7
"""A rise of chi2 by more than this fraction (plus 1e-12) is a climb; less is rounding
(a chain without closures has chi2 near 1e-27), well inside the back-end's 1e-6 for
refusing a result."""


@dataclass
class SmootherConfig:
    """Settings of :class:`IncrementalSmoother`.

    Attributes
    ----------
    relinearize_threshold : float
        A pose is relinearized when a rotation component of its ``delta`` is above this,
        or a translation component above ``relinearize_translation_factor`` times this
        (:mod:`~graph_slam_backend.solver.relinearization`; iSAM2's 0.1, which iSAM2
        compares with every component).
    relinearize_translation_factor : float
        The translation components' bound over ``relinearize_threshold``; 1 (the default):
        iSAM2's test.  A translation step adds no error to the linear model (the errors
        are linear in the translations at fixed rotations); a long loop's closure moves
        the far poses so: on the 3D scale drive (10k keyframes, a tick per 100) every
        relinearization by iSAM2's test was a translation over 0.1, none a rotation.  A
        larger factor re-eliminates less per tick, and each tick's estimate ends further
        from the converged one (the rotation columns of the Jacobians depend on the
        relative translations): ``bench/README.md``, "Issue 24: the top's size".
    max_relinearized : int
        Most poses relinearized per round, largest ``delta`` first (0: no limit).
    weight_threshold : float
        A robust-kernel weight that moved by more than this re-weights its edge.
    max_rounds : int
        Most eliminations per update (the first included), not counting those that stop
        a climb (:data:`CLIMB_FRACTIONS`).
    more_rounds_above : float
        A further round runs only while more poses than this multiple of the update's new
        poses have a ``delta`` above ``relinearize_threshold`` (a correction that spread
        far: a loop closed).  Streaming city10000 (a round per 100 poses), one round left
        9 ticks more than 10 % above the converged chi2 (+226 % at 1601 keyframes); with
        ``2`` rounds above ``4`` every tick was within 3 %, for about 15 % more time.  A
        third round changed no tick's chi2 by more than rounding there and cost 10 % more
        (sphere2500: 15 %).  With the new poses placed first (``place_iterations``) one
        round leaves city10000 at +4.3 % at worst, two at +0.03 %.
    time_budget : float
        Seconds per update: no further round starts when the next would end past it.
    reorder_ratio : float
        When the tree holds more than this multiple of the fill a fresh ordering gives
        (checked every ``reorder_check`` updates), the next update re-eliminates all.
    reorder_check : int
        Updates between two fill checks.
    place_iterations : int
        Before an update linearizes them, the poses added since the last one are placed
        by up to this many Gauss-Newton iterations over them alone, the poses their edges
        reach held at the estimate (:mod:`~graph_slam_backend.solver.placement`); 0: as
        given.  Streaming city10000 and sphere2500 (a tick per 100 poses), every tick then
        ended within 0.05 % of the converged chi2 (before: +2.5 % and +330 % at worst), in
        less time in all: sphere2500 needed no second round.  Two iterations placed as well
        as three or ten, a little faster; one left +1.7 % at a sphere2500 tick.
    wildfire_threshold : float
        An update's back-substitution solves the re-eliminated top and, below it, a kept
        subtree only while its separator's ``delta`` moved by more than this (the largest
        component; iSAM2's partial update, GTSAM's ``wildfireThreshold``, whose default is
        0.001; :mod:`~graph_slam_backend.solver.tree_solve`); 0: the whole tree every time.
        The refinement always solves the whole tree.
    kernels : RobustKernels
        Robust kernels per edge kind.
    """

    relinearize_threshold: float = 0.1
    relinearize_translation_factor: float = 1.0
    max_relinearized: int = 0
    weight_threshold: float = 0.05
    max_rounds: int = 2
    more_rounds_above: float = 4.0
    time_budget: float = math.inf
    reorder_ratio: float = 2.0
    reorder_check: int = 20
    place_iterations: int = 2
    wildfire_threshold: float = 1e-3
    kernels: RobustKernels = field(default_factory=RobustKernels)


@dataclass
class UpdateReport:
    """What one update or refinement did."""

    rounds: int = 0
    climbs: int = 0
    placed: int = 0
    relinearized: int = 0
    reweighted: int = 0
    eliminated_poses: int = 0
    eliminated_cliques: int = 0
    solved_cliques: int = 0
    full: bool = False
    chi2: float = math.nan
    chi2_history: list[float] = field(default_factory=list)
    time_s: float = 0.0
    stats: list[TreeStats] = field(default_factory=list)
