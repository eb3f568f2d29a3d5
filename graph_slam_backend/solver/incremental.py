"""Incremental smoothing: a Gauss-Newton whose cost per update follows the change (iSAM2-style).

The smoother keeps every pose's *linearization point* ``theta`` and the current solution
``delta`` of the linear system built at those points (estimate ``theta [+] delta``), with the
factorization held by a :class:`~graph_slam_backend.solver.bayes_tree.BayesTree`.  An
:meth:`IncrementalSmoother.update`:

1. takes the poses and edges added (or removed: the consistency gate) since the last one;
2. relinearizes the poses whose ``delta`` has a rotation component over
   ``relinearize_threshold`` or a translation component over
   ``relinearize_translation_factor`` times it
   (:mod:`~graph_slam_backend.solver.relinearization`; largest first, up to
   ``max_relinearized``), and re-weights the edges whose robust-kernel weight moved by
   more than ``weight_threshold`` (a weight change is a relinearization of that edge);
3. re-eliminates only the cliques of the poses those changes touch and their ancestors,
   and back-substitutes the re-eliminated top and the kept subtrees whose separator's
   ``delta`` moved by more than ``wildfire_threshold`` (iSAM2's partial update);
4. repeats 2-3 while many poses still exceed the threshold (``more_rounds_above``), up to
   ``max_rounds`` rounds and within ``time_budget``.

:meth:`IncrementalSmoother.refine` relinearizes every pose each round until chi2 stops
falling by more than ``relative_tolerance``: Gauss-Newton to batch precision on the kept
tree (the batch optimizer's optimum), each round solving the whole tree.  Fixed poses are
not variables; edges to them enter as unary factors.  Nothing here imports ROS; the tree
kernels are compiled loops built with the package (``tree_loops.pxi`` and
``solve_loops.pxi`` in ``loops``) or plain Python (``tree_elimination``, ``tree_solve``).
"""

from __future__ import annotations

import time

import numpy as np

from graph_slam_backend.geometry import group
from graph_slam_backend.graph.growable import GrowableArray
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.bayes_tree import BayesTree
from graph_slam_backend.solver.estimate_cache import EstimateCache
from graph_slam_backend.solver.linear_system import edge_blocks
from graph_slam_backend.solver.ordering import pose_ordering
from graph_slam_backend.solver.placement import place_new_poses
from graph_slam_backend.solver.relinearization import largest_components, over_threshold
from graph_slam_backend.solver.residuals import edge_terms, retract, weighted_squares
from graph_slam_backend.solver.smoother_config import (
    CLIMB_FRACTIONS,
    CLIMB_TOLERANCE,
    SmootherConfig,
    UpdateReport,
)
from graph_slam_backend.solver.tree_arrays import FactorBlocks, csc

__all__ = ["CLIMB_FRACTIONS", "CLIMB_TOLERANCE", "IncrementalSmoother", "SmootherConfig",
           "UpdateReport", "largest_components"]


class IncrementalSmoother:
    """Poses, edges and the Bayes tree of one pose graph, updated as the graph grows.

    Parameters
    ----------
    dim
        2 or 3.
    config
        Settings (:class:`SmootherConfig`).
    """

    def __init__(self, dim: int, config: SmootherConfig | None = None) -> None:
        self.dim = int(dim)
        g = group(self.dim)
        self.d, self.p = g.TANGENT_SIZE, g.POSE_SIZE
        self.config = config or SmootherConfig()
        self.graph = PoseGraph(self.dim)  # its poses are the linearization points theta
        self.delta = np.zeros((0, self.d))
        self._enabled = GrowableArray((), bool)  # per edge: off while the gate tests it
        self._weights = GrowableArray((), float)  # per edge, the IRLS weight linearized with
        self._marked = GrowableArray((), bool)  # per pose: re-eliminate at the next update
        self.tree = BayesTree(self.d)
        self._cache = EstimateCache(self.dim, self.p, self.d)  # the estimate and its costs
        self._new_poses = np.zeros(0, np.int64)  # added since the last update or refinement
        self._first_new = 0
        self._updates = 0
        self._full_next = True
        self.failed = False  # set by a caller whose update raised: the state is not usable

    # ---------------------------------------------------------------- the graph
    @property
    def num_poses(self) -> int:
        """Poses held (fixed ones included)."""
        return self.graph.num_poses

    @property
    def num_edges(self) -> int:
        """Edges held."""
        return self.graph.num_edges

    @property
    def theta(self) -> np.ndarray:
        """The linearization points, ``(N, pose_size)`` (a view)."""
        return self.graph.poses

    @property
    def fixed(self) -> np.ndarray:
        """Which poses are held fixed."""
        return self.graph.fixed

    @property
    def enabled(self) -> np.ndarray:
        """Per edge, whether it is in the objective (:meth:`set_enabled`)."""
        return self._enabled.view()

    @property
    def pending(self) -> bool:
        """Whether poses or edges changed since the last elimination (the tree is behind)."""
        return bool(self._marked.view().any())

    @property
    def tree_current(self) -> bool:
        """Whether the tree factors the held graph at ``theta`` (its pair covariances hold)."""
        return not (self.failed or self._full_next or self.pending)

    @property
    def weights(self) -> np.ndarray:
        """Per edge, the robust-kernel weight its linearization used."""
        return self._weights.view()

    def add_poses(self, poses: np.ndarray, fixed: np.ndarray | None = None) -> None:
        """Append poses (their initial estimate); ``fixed`` marks those held constant."""
        poses = np.asarray(poses, float).reshape(-1, self.p)
        k = poses.shape[0]
        fixed = np.zeros(k, bool) if fixed is None else np.asarray(fixed, bool).reshape(k)
        self.graph.add_poses(poses, fixed=fixed)
        self.delta = np.concatenate([self.delta, np.zeros((k, self.d))])
        self._marked.append(~fixed)
        self._new_poses = np.arange(self._first_new, self.num_poses)
        self.tree.resize(self.num_poses)

    def add_edges(self, edge_i: np.ndarray, edge_j: np.ndarray, measurements: np.ndarray,
                  information: np.ndarray, kind: np.ndarray) -> None:
        """Append edges (pose indices must exist); their poses are re-eliminated next.

        The information matrices are taken as they are (the back-end checked them; a g2o
        file's indefinite ones were repaired or accepted on load).
        """
        new = self.graph.add_edges(edge_i, edge_j, measurements, information, kind,
                                   check_definite=False)
        self._weights.append(np.ones(new.size))
        self._enabled.append(np.ones(new.size, bool))
        self._mark_edges(new)

    def remove_edges(self, edges: np.ndarray) -> None:
        """Remove edges (indices into the current list); their poses are re-eliminated."""
        edges = np.unique(np.asarray(edges, np.int64))
        if not edges.size:
            return
        self._mark_edges(edges)
        keep = np.ones(self.num_edges, bool)
        keep[edges] = False
        self.graph.remove_edges(edges)
        self._cache.keep_edges(keep)
        self._weights.keep(keep)
        self._enabled.keep(keep)

    def set_enabled(self, edges: np.ndarray, enabled: bool) -> None:
        """Take edges out of the objective or put them back, in place (re-eliminated next).

        Edges put back get weight 1 until an update that runs the kernels re-weights them.
        """
        edges = np.asarray(edges, np.int64)
        self._enabled.view()[edges] = enabled
        if enabled:
            self.weights[edges] = 1.0
        self._mark_edges(edges)

    def _mark_edges(self, edges: np.ndarray) -> None:
        """Mark the poses of ``edges`` (indices or a mask) for re-elimination."""
        marked = self._marked.view()
        marked[self.graph.edge_i[edges]] = True
        marked[self.graph.edge_j[edges]] = True

    def estimate(self) -> np.ndarray:
        """Return the estimate ``theta [+] delta``, shape ``(N, pose_size)`` (a new array)."""
        return self._cache.estimate(self.theta, self.delta).copy()

    def estimate_view(self) -> np.ndarray:
        """Return the estimate the smoother keeps (a view: do not write to it, nor keep it)."""
        return self._cache.estimate(self.theta, self.delta)

    def squares_at_estimate(self) -> np.ndarray:
        """Return every edge's ``e^T Omega e`` at the estimate (kept: do not write to it).

        Re-taken only for the edges the last changes touched
        (:class:`~graph_slam_backend.solver.estimate_cache.EstimateCache`), bit for bit
        ``squared_errors(estimate())``.
        """
        return self._cache.squares(self.graph, self.theta, self.delta)

    def squared_errors(self, poses: np.ndarray, edges: np.ndarray | None = None) -> np.ndarray:
        """Return ``e^T Omega e`` of edges (default all) at ``poses``."""
        sel = slice(None) if edges is None else edges
        errors = edge_terms(self.dim, poses, self.graph.edge_i[sel], self.graph.edge_j[sel],
                            self.graph.measurements[sel], False)[0]
        return weighted_squares(errors, self.graph.information[sel])

    def squared_errors_at_estimate(self, edges: np.ndarray) -> np.ndarray:
        """Return ``squared_errors(estimate(), edges)``, retracting only the edges' poses."""
        i, j = self.graph.edge_i[edges], self.graph.edge_j[edges]
        ends = np.concatenate([i, j])
        at = retract(self.dim, self.theta[ends], self.delta[ends])  # row by row
        k = np.arange(i.size)
        errors = edge_terms(self.dim, at, k, k + i.size, self.graph.measurements[edges],
                            False)[0]
        return weighted_squares(errors, self.graph.information[edges])

    def cost(self) -> float:
        """Return the cost at the estimate (:meth:`objective` of every edge)."""
        return self.objective(self.squares_at_estimate())[0]

    def objective(self, squares: np.ndarray) -> tuple[float, np.ndarray]:
        """Return the cost (robust where kernels are set) and the IRLS weights.

        ``squares`` of every edge; a disabled edge costs nothing.
        """
        squares = np.where(self._enabled.view(), squares, 0.0)
        kernels = self.config.kernels
        if not kernels.active:
            return float(np.sum(squares)), np.ones_like(squares)
        cost, weights = kernels.cost_and_weight(squares, self.graph.edge_kind)
        return float(np.sum(cost)), weights

    def last_marginal(self) -> np.ndarray | None:
        """Return the newest pose's marginal covariance when it sits at the tree's root."""
        if not self.num_poses or self.fixed[-1]:
            return None
        return self.tree.root_marginal(self.num_poses - 1)

    # ------------------------------------------------------------- linearizing
    def _factors_in(self, mask: np.ndarray) -> FactorBlocks:
        """Linearize, at ``theta``, the edges whose free poses all lie in ``mask``."""
        i, j = self.graph.edge_i, self.graph.edge_j
        inside_i = mask[i] | self.fixed[i]
        inside_j = mask[j] | self.fixed[j]
        sel = np.flatnonzero(inside_i & inside_j & (mask[i] | mask[j]))
        fi, fj = i[sel], j[sel]
        graph = self.graph
        e, a, b = edge_terms(self.dim, self.theta, fi, fj, graph.measurements[sel], True)
        h, g = edge_blocks(a, b, graph.information[sel], e,
                           self.weights[sel] * self._enabled.view()[sel])
        hii, hij, hjj = h[:, 0], h[:, 1], h[:, 3]
        gi, gj = g[:, 0], g[:, 1]
        # an edge to a fixed pose is a unary factor on the free one
        i_fixed = self.fixed[fi]
        j_fixed = self.fixed[fj]
        pose_i = np.where(i_fixed, fj, fi)
        pose_j = np.where(i_fixed | j_fixed, -1, fj)
        hii = np.where(i_fixed[:, None, None], hjj, hii)
        gi = np.where(i_fixed[:, None], gj, gi)
        return FactorBlocks(pose_i, pose_j, hii, hij, hjj, gi, gj)

    def _stale(self, threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(over, size)``: the free poses to relinearize at ``threshold``, and their size.

        :func:`~graph_slam_backend.solver.relinearization.over_threshold`: a rotation
        component over ``threshold`` or a translation component over
        ``relinearize_translation_factor`` times it.
        """
        over, size = over_threshold(self.dim, self.delta, threshold,
                                    self.config.relinearize_translation_factor)
        return over & ~self.fixed, size

    def _over(self, threshold: float) -> np.ndarray:
        """Return a mask over poses: free, to relinearize at ``threshold`` (:meth:`_stale`)."""
        return self._stale(threshold)[0]

    def _relinearize(self, count_limit: int, threshold: float) -> int:
        """Move ``theta`` of the poses :meth:`_stale` names, largest first; mark them."""
        stale, size = self._stale(threshold)
        over = np.flatnonzero(stale)
        if count_limit and over.size > count_limit:
            over = over[np.argsort(-size[over], kind="stable")[:count_limit]]
        if not over.size:
            return 0
        self.theta[over] = retract(self.dim, self.theta[over], self.delta[over])
        self.delta[over] = 0.0
        moved = np.zeros(self.num_poses, bool)
        moved[over] = True
        self._mark_edges(moved[self.graph.edge_i] | moved[self.graph.edge_j])
        return int(over.size)

    def _reweight(self, squares: np.ndarray, threshold: float) -> int:
        """Take the kernels' weights at the estimate; mark the edges whose weight moved.

        Only weights that moved by more than ``threshold`` are taken (``weight_threshold`` in
        an update; 0 in the refinement, whose fixed point must be the robust optimum).
        """
        if not self.config.kernels.active:
            return 0
        _, weights = self.objective(squares)
        moved = np.abs(weights - self.weights) > threshold
        self.weights[moved] = weights[moved]
        self._mark_edges(moved)
        return int(moved.sum())

    # --------------------------------------------------------------- updating
    def _eliminate(self, report: UpdateReport, full: bool = False, exact: bool = False) -> None:
        """Re-eliminate the marked poses' part of the tree (or all of it) and solve.

        The solve is partial (``wildfire_threshold``) unless ``exact``.
        """
        free = ~self.fixed
        if full:
            self.tree.clear()
            self.tree.resize(self.num_poses)
            marked = np.flatnonzero(free)
            report.full = True
        else:
            marked = np.flatnonzero(self._marked.view() & free)
        if marked.size:
            stats = self.tree.eliminate(marked, free, self._factors_in,
                                        self._constrained_order())
            report.stats.append(stats)
            report.eliminated_poses += stats.poses
            report.eliminated_cliques += stats.cliques
        self._marked.view()[:] = False
        report.solved_cliques += self.tree.solve(
            self.delta, 0.0 if exact else self.config.wildfire_threshold)

    def _constrained_order(self) -> np.ndarray:
        """Return the poses to order last in a re-eliminated top: the newest free one.

        iSAM2 orders all the poses new edges touch last, so that the next update's top
        stays small.  Here that cost more than it saved: streaming sphere2500 (a tick per
        100 poses) took 1.70 s with the 100 new poses last, 1.27 s with the newest alone,
        city10000 2.89 s against 2.45 s (``bench/bench_incremental.py``).  The newest pose
        stays last of all: its root clique gives its marginal (:meth:`last_marginal`).
        """
        return np.flatnonzero(~self.fixed)[-1:].astype(np.int64)

    def update(self, relinearize_threshold: float | None = None) -> UpdateReport:
        """Take what was added or removed, relinearize, re-eliminate, solve (module doc).

        ``relinearize_threshold`` overrides the configured one for this update.
        """
        start = time.perf_counter()
        cfg = self.config
        threshold = cfg.relinearize_threshold if relinearize_threshold is None \
            else relinearize_threshold
        report = UpdateReport()
        self._updates += 1
        full = self._full_next or self._needs_reorder()
        self._full_next = False
        dropped = self._place_new_poses(report)
        longest = 0.0
        for round_ in range(max(cfg.max_rounds, 1)):
            began = time.perf_counter()
            if round_ and (began - start + longest > cfg.time_budget
                           or int(self._over(threshold).sum())
                           <= cfg.more_rounds_above * max(self._new_poses.size, 1)):
                break
            squares = self.squares_at_estimate()
            report.chi2_history.append(self.objective(squares)[0] + dropped)
            dropped = 0.0  # the first entry: the cost before the placement
            report.reweighted += self._reweight(squares, cfg.weight_threshold)
            relinearized = self._relinearize(cfg.max_relinearized, threshold)
            report.relinearized += relinearized
            if round_ and not (relinearized or self._marked.view().any()):
                break
            self._eliminate(report, full=full and round_ == 0)
            report.rounds += 1
            longest = max(longest, time.perf_counter() - began)
        report.chi2 = self.cost()
        report.chi2_history.append(report.chi2)
        self._stop_a_climb(report, threshold)
        report.time_s = time.perf_counter() - start
        self._first_new = self.num_poses
        return report

    def _stop_a_climb(self, report: UpdateReport, threshold: float) -> None:
        """After an update that raised the cost, relinearize more until it does not.

        Near the optimum, a step solved at linearization points of different ages can rise
        a little (city10000 streamed: once in 100 ticks, +1.8e-4 of chi2, after a tick
        without closures); a round at a tenth of the threshold, then one at every pose
        (Gauss-Newton's own step), takes it down again.  When the solve was partial
        (``wildfire_threshold``), the whole back-substitution of the same tree comes first,
        since the kept subtrees' ``delta`` may be what rose.
        """
        start = report.chi2_history[0]
        bound = start + CLIMB_TOLERANCE * abs(start) + 1e-12
        if report.chi2 > bound and self.config.wildfire_threshold > 0.0:
            report.solved_cliques += self.tree.solve(self.delta, 0.0)
            report.chi2 = self.cost()
            report.chi2_history.append(report.chi2)
        for fraction in CLIMB_FRACTIONS:
            if report.chi2 <= bound:
                return
            report.relinearized += self._relinearize(0, fraction * threshold)
            self._eliminate(report)
            report.rounds += 1
            report.climbs += 1
            report.chi2 = self.cost()
            report.chi2_history.append(report.chi2)

    def _place_new_poses(self, report: UpdateReport) -> float:
        """Place the poses added since the last update (``place_iterations``); return the drop.

        Not when every pose is new (the first update, a rebuilt smoother): nothing is held
        then, and the update is a whole solve anyway.
        """
        new = np.arange(self._first_new, self.num_poses)
        new = new[~self.fixed[new]]
        if not (self._first_new and new.size):
            return 0.0
        placed = place_new_poses(self.graph, self.estimate(), new, self.config.kernels,
                                 self.config.place_iterations)
        if placed is None:
            return 0.0
        self.theta[new] = placed[0]
        self.delta[new] = 0.0
        report.placed = int(new.size)
        return placed[1]

    def refine(self, relative_tolerance: float = 1e-9, max_iterations: int = 100) -> UpdateReport:
        """Gauss-Newton to convergence: every round relinearizes every pose (module doc).

        Stops when a round lowers the cost by at most ``relative_tolerance`` of it, or when
        a round raises it (the best estimate is kept: ``theta`` at it, ``delta`` zero).
        """
        start = time.perf_counter()
        report = UpdateReport()
        self._eliminate(report, full=True)  # takes what was added; delta from all of it
        chi2 = self.cost()
        report.chi2_history.append(chi2)
        for _ in range(max_iterations):
            previous_theta, previous_delta = self.theta.copy(), self.delta.copy()
            self._relinearize(0, 0.0)
            squares = self.squared_errors(self.theta)
            report.reweighted += self._reweight(squares, 0.0)
            self._eliminate(report, exact=True)
            report.rounds += 1
            new = self.cost()
            report.chi2_history.append(new)
            if not new <= chi2:  # a Gauss-Newton step that climbed: keep the better one
                self.graph.set_poses(previous_theta)
                self.delta = previous_delta
                self._full_next = True
                break
            decrease, chi2 = chi2 - new, new
            if decrease <= relative_tolerance * chi2:
                break
        report.chi2 = chi2
        report.time_s = time.perf_counter() - start
        self._first_new = self.num_poses
        return report

    def _needs_reorder(self) -> bool:
        """Every ``reorder_check`` updates: whether the tree's fill outgrew a fresh order's."""
        cfg = self.config
        if self._updates % max(cfg.reorder_check, 1) or not self.tree.factor_entries:
            return False
        fresh = fresh_fill(self)
        return self.tree.factor_entries > cfg.reorder_ratio * fresh


def fresh_fill(smoother: IncrementalSmoother) -> int:
    """Return the scalars the tree would hold were the whole graph re-eliminated now.

    A fresh AMD order of the free poses, postordered, grouped into cliques as
    :class:`~graph_slam_backend.solver.bayes_tree.BayesTree` groups them (``find_cliques``
    with its ``max_frontal`` and ``relax``), each clique's ``(f + s) f``: the tree's own
    count (:attr:`~graph_slam_backend.solver.bayes_tree.BayesTree.factor_entries`), so the
    two compare like for like.
    """
    free = ~smoother.fixed
    index = np.full(smoother.num_poses, -1, np.int64)
    index[free] = np.arange(int(free.sum()))
    i, j = index[smoother.graph.edge_i], index[smoother.graph.edge_j]
    pair = (i >= 0) & (j >= 0) & (i != j)
    n = int(free.sum())
    order = pose_ordering(n, i[pair], j[pair])
    tree = smoother.tree
    kernels = tree.kernels
    position = np.empty(n, np.int64)
    position[order] = np.arange(n)
    pi, pj = position[i[pair]], position[j[pair]]
    lo, hi = np.minimum(pi, pj), np.maximum(pi, pj)
    post = kernels["postorder"](kernels["elimination_tree"](n, *csc(n, hi, lo)))
    relabel = np.empty(n, np.int64)
    relabel[post] = np.arange(n)
    lo, hi = relabel[lo], relabel[hi]
    ptr, idx = csc(n, np.minimum(lo, hi), np.maximum(lo, hi))
    parent, sptr, _ = kernels["symbolic_structure"](n, ptr, idx)
    count = np.diff(sptr)
    _, first = kernels["find_cliques"](parent, count, tree.max_frontal, tree.relax)
    last = np.append(first[1:], n) - 1
    f, sep = (last - first + 1) * smoother.d, count[last] * smoother.d
    return int(((f + sep) * f).sum())
