"""The objective of a factor graph at one estimate, as the optimizer's iterations see it.

The counterpart of :mod:`graph_slam_backend.solver.linearization` for graphs with points and
factor kinds beside the pose-pose edges: the same interface (``chi2``, ``system()``,
``gradient()``, ``poses``) so that the one Gauss-Newton / Levenberg-Marquardt loop of
:mod:`graph_slam_backend.solver.optimizer` runs on it unchanged. The pose-pose edges go
through the pose graph's own error, Jacobian and fill code (robust kernels and fixed edge
weights apply to them as in a pose graph); each other kind adds its blocks
(:mod:`graph_slam_backend.solver.factor_system`). The pose and position priors take the
kernel ``kernels.priors`` and fixed per-prior weights (IRLS as for the edges: cost
``w rho(s)``, information scaled by ``w rho'(s)``); the observations are least squares.

:class:`FactorProblem` is the structure (gauge, layout, pattern) of one graph; it is built
once and every linearization refers to it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.solver.factor_system import (
    FactorSlots,
    KindPositions,
    VariableLayout,
    factor_pattern,
    kind_blocks,
    variable_layout,
)
from graph_slam_backend.solver.linear_system import (
    SparsityPattern,
    gradient_values,
    hessian_values,
)
from graph_slam_backend.solver.linearization import Objective
from graph_slam_backend.solver.point_factors import bearing_range_terms, observation_terms
from graph_slam_backend.solver.prior_factors import pose_prior_terms, position_prior_terms
from graph_slam_backend.solver.residuals import edge_terms, linearize, weighted_squares

LOG = logging.getLogger(__name__)

#: A point's own information (the sum of ``J_l^T Omega J_l`` over its observations) whose
#: smallest eigenvalue is below this fraction of its largest cannot be determined.
UNDETERMINED_RATIO = 1e-10

#: The kinds beside the pose-pose edges, in the order of every per-kind list here.
KINDS = ("observations", "bearing_ranges", "pose_priors", "position_priors")
#: Index in ``prior_weights`` of the kinds that take the prior kernel and weights.
_PRIOR_SLOT = {2: 0, 3: 1}


class UndeterminedError(ValueError):
    """Raised when the estimate of a point is not finite and nothing could start it."""


def factor_gauge(graph: FactorGraph) -> np.ndarray:
    """Return the poses to hold fixed.

    The graph's own fixed poses; when there are none and no factor ties a pose to the world
    (no prior), the first pose, as for pose graphs.
    """
    fixed = graph.poses.fixed.copy()
    if graph.poses.num_poses and not fixed.any() and not graph.has_absolute_factors:
        fixed[0] = True
    return fixed


def undetermined_points(graph: FactorGraph) -> np.ndarray:
    """Return which points the observations cannot determine (at the graph's estimate).

    A point is determined when its own information block, the sum of ``J_l^T Omega J_l``
    over its observations, is positive definite: never observed, observed only along one
    direction (e.g. a bearing without range), at zero range, or with a singular
    information, it is not.
    """
    dim = graph.dim
    block = np.zeros((graph.num_points, dim, dim))
    x = graph.poses.poses
    for obs in (graph.observations, graph.bearing_ranges):
        if not obs.count:
            continue
        if obs is graph.observations:
            _, _, j_point = observation_terms(dim, x, graph.points, obs.pose, obs.point,
                                              obs.measurement, obs.offset)
        else:
            _, _, j_point = bearing_range_terms(x, graph.points, obs.pose, obs.point,
                                                obs.measurement)
        own = (np.swapaxes(j_point, 1, 2) @ obs.information @ j_point).reshape(obs.count, -1)
        own = np.where(np.isfinite(own), own, 0.0)
        for entry in range(dim * dim):  # dim^2 bincounts, not a loop over points
            block.reshape(-1, dim * dim)[:, entry] += np.bincount(
                obs.point, own[:, entry], minlength=graph.num_points)
    eig = np.linalg.eigvalsh(block) if graph.num_points else np.zeros((0, dim))
    top = np.maximum(eig[:, -1], 0.0) if graph.num_points else np.zeros(0)
    return ~(eig[:, 0] > UNDETERMINED_RATIO * np.maximum(top, 1e-300))


@dataclass
class FactorProblem:
    """One factor graph's structure: gauge, layout, pattern, and each kind's positions."""

    graph: FactorGraph
    objective: Objective
    layout: VariableLayout
    pattern: SparsityPattern
    kinds: list[KindPositions]
    ordering: np.ndarray
    undetermined: int
    kind_hessian_position: np.ndarray = None  # type: ignore[assignment]
    kind_gradient_position: np.ndarray = None  # type: ignore[assignment]
    #: Fixed weights of the pose priors and of the position priors (``None``: all 1).
    prior_weights: tuple = (None, None)

    def __post_init__(self) -> None:
        """Concatenate the positions of the kinds that have factors, in kind order."""
        used = [k for k in self.kinds if k.hessian.shape[0]]
        self.kind_hessian_position = np.concatenate(
            [k.hessian.reshape(-1) for k in used] + [np.zeros(0, np.int64)])
        self.kind_gradient_position = np.concatenate(
            [k.gradient.reshape(-1) for k in used] + [np.zeros(0, np.int64)])

    @classmethod
    def build(cls, graph: FactorGraph, objective: Objective,
              prior_weights: tuple = (None, None)) -> FactorProblem:
        """Compute the structure; points that cannot be determined are held and reported.

        ``prior_weights``: fixed weights of the pose priors and of the position priors.
        """
        held = undetermined_points(graph)
        if held.any():
            LOG.warning("%d of %d points cannot be determined by their observations; held "
                        "at their initial estimate", int(held.sum()), graph.num_points)
        if not np.all(np.isfinite(graph.points[~held])):
            raise UndeterminedError("a point's estimate is not finite")
        dim = graph.dim
        layout = variable_layout(graph.poses.num_poses, graph.poses.tangent_size,
                                 graph.num_points, dim, factor_gauge(graph), held)
        obs, pp, xp = graph.observations, graph.pose_priors, graph.position_priors
        br = graph.bearing_ranges
        slots = [FactorSlots((layout.pose_node(obs.pose), layout.point_node(obs.point))),
                 FactorSlots((layout.pose_node(br.pose), layout.point_node(br.point))),
                 FactorSlots((layout.pose_node(pp.pose),)),
                 FactorSlots((layout.pose_node(xp.pose),))]
        pattern, kinds, ordering = factor_pattern(layout, graph.poses.edge_i,
                                                  graph.poses.edge_j, slots)
        return cls(graph, objective, layout, pattern, kinds, ordering, int(held.sum()),
                   prior_weights=tuple(None if w is None else np.asarray(w, float)
                                       for w in prior_weights))

    def kind_costs(self, terms: list) -> tuple[float, list]:
        """Return the other kinds' objective and per-factor IRLS weights (``None``: 1)."""
        total, weights = 0.0, [None] * len(KINDS)
        kernel = self.objective.kernels.priors
        for index, kind in enumerate(terms):
            if kind is None:
                continue
            s = weighted_squares(kind[0], kind[2])
            prior = index in _PRIOR_SLOT
            fixed = self.prior_weights[_PRIOR_SLOT[index]] if prior else None
            if prior and kernel.name != "none":
                s, w = kernel.cost_and_weight(s)
                weights[index] = w if fixed is None else w * fixed
            elif fixed is not None:
                weights[index] = fixed
            total += float(np.sum(s if fixed is None else s * fixed))
        return total, weights

    def residual_count(self) -> int:
        """Return the number of scalar residuals of every factor."""
        g = self.graph
        return (g.poses.num_edges * g.poses.tangent_size + g.observations.count * g.dim
                + g.bearing_ranges.count * 2 + g.pose_priors.count * g.poses.tangent_size
                + g.position_priors.count * g.dim)

    def kind_terms(self, poses: np.ndarray, points: np.ndarray, jacobians: bool) -> list:
        """Return ``(errors, jacobians per slot, information)`` of every other kind.

        An empty kind is ``None`` (nothing is evaluated for it).
        """
        g, dim = self.graph, self.graph.dim
        obs, pp, xp, br = g.observations, g.pose_priors, g.position_priors, g.bearing_ranges
        out: list = [None] * len(KINDS)
        if obs.count:
            e_o, jx, jl = observation_terms(dim, poses, points, obs.pose, obs.point,
                                            obs.measurement, obs.offset, jacobians)
            out[0] = (e_o, (jx, jl), obs.information)
        if br.count:
            e_b, jx, jl = bearing_range_terms(poses, points, br.pose, br.point,
                                              br.measurement, jacobians)
            out[1] = (e_b, (jx, jl), br.information)
        if pp.count:
            e_p, jp = pose_prior_terms(dim, poses, pp.pose, pp.measurement, pp.offset,
                                       jacobians)
            out[2] = (e_p, (jp,), pp.information)
        if xp.count:
            e_x, jq = position_prior_terms(dim, poses, xp.pose, xp.measurement, jacobians)
            out[3] = (e_x, (jq,), xp.information)
        return out

    def start(self, poses: np.ndarray | None = None, points: np.ndarray | None = None
              ) -> FactorLinearization:
        """Return the linearization at an estimate (default: the graph's)."""
        return FactorLinearization(self, self.graph.poses.poses.copy() if poses is None
                                   else poses, self.graph.points.copy() if points is None
                                   else points)

    def candidate(self, old: FactorLinearization, dx: np.ndarray, final: bool = False
                  ) -> FactorLinearization:
        """Return the linearization after the step ``dx`` from ``old``."""
        d_pose, d_point = self.layout.increments(dx)
        retract = se2.retract if self.graph.dim == 2 else se3.retract
        return FactorLinearization(self, retract(old.poses, d_pose), old.points + d_point)


class FactorLinearization:
    """The errors and objective of a factor graph at one estimate; ``H`` and ``b`` on use."""

    def __init__(self, problem: FactorProblem, poses: np.ndarray, points: np.ndarray) -> None:
        self.problem, self.poses, self.points = problem, poses, points
        pg = problem.graph.poses
        self.edge_errors = edge_terms(pg.dim, poses, pg.edge_i, pg.edge_j, pg.measurements,
                                      False)[0]
        chi2, self._weights = problem.objective.evaluate(self.edge_errors)
        self._terms = problem.kind_terms(poses, points, jacobians=False)
        self._linearized = False
        kinds, self._kind_weights = problem.kind_costs(self._terms)
        self.chi2 = chi2 + kinds
        self._gradient: np.ndarray | None = None
        self._h_data: np.ndarray | None = None
        self._ab: tuple[np.ndarray, np.ndarray] | None = None
        self._kind_h: np.ndarray | float | None = None
        self._kind_g: np.ndarray | float = 0.0

    def _edge_jacobians(self) -> tuple[np.ndarray, np.ndarray]:
        if self._ab is None:
            _, a, b = linearize(self.problem.graph.poses, self.poses)
            self._ab = (a, b)
        return self._ab

    def gradient(self) -> np.ndarray:
        """Return ``b`` over the free variables (computed on first use)."""
        if self._gradient is None:
            p = self.problem
            if p.graph.poses.num_edges:
                a, b = self._edge_jacobians()
                grad = gradient_values(p.pattern, a, b, p.graph.poses.information,
                                       self.edge_errors, self._weights)
            else:
                grad = np.zeros(p.pattern.num_vars)
            grad += self._kind_sums(hessian=False)
            self._gradient = grad
        return self._gradient

    def system(self) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(H data, b)`` (computed on first use)."""
        if self._h_data is None:
            p = self.problem
            if p.graph.poses.num_edges:
                a, b = self._edge_jacobians()
                h = hessian_values(p.pattern, a, b, p.graph.poses.information, self._weights)
            else:
                h = np.zeros(p.pattern.nnz)
            h += self._kind_sums(hessian=True)
            self._h_data = h
        return self._h_data, self.gradient()

    def _kind_sums(self, hessian: bool) -> np.ndarray | float:
        """Return the other kinds' blocks summed into ``H``'s data or ``b`` (0 if none).

        ``H`` and ``b`` are built together the first time either is asked for.
        """
        if self._kind_h is None:
            if not self._linearized:  # the errors came with the chi2; Jacobians on use
                self._terms = self.problem.kind_terms(self.poses, self.points, True)
                self._linearized = True
            h_vals, g_vals = [], []
            for terms, weight in zip(self._terms, self._kind_weights, strict=True):
                if terms is not None:
                    omega = terms[2] if weight is None else terms[2] * weight[:, None, None]
                    h, g = kind_blocks(terms[1], omega, terms[0])
                    h_vals.append(h.reshape(-1))
                    g_vals.append(g.reshape(-1))
            p = self.problem
            if not h_vals:
                self._kind_h, self._kind_g = 0.0, 0.0
            else:
                self._kind_h = np.bincount(p.kind_hessian_position, np.concatenate(h_vals),
                                           minlength=p.pattern.nnz + 1)[:-1]
                self._kind_g = np.bincount(p.kind_gradient_position, np.concatenate(g_vals),
                                           minlength=p.pattern.num_vars + 1)[:-1]
        return self._kind_h if hessian else self._kind_g
