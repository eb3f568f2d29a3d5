"""The objective and its linearization at one estimate, as the iterations of the optimizer see it.

:class:`Objective` is what is minimized (the information-weighted squared errors, with fixed
per-edge weights and robust kernels); :class:`Linearization` holds one estimate's errors and
chi2 and builds, on first use only, its Jacobians, gradient and ``H``.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.linear_system import (
    SparsityPattern,
    gradient_values,
    hessian_values,
)
from graph_slam_backend.solver.residuals import evaluate, linearize, weighted_squares


class Objective:
    """What is minimized: per-edge weights (fixed) and robust kernels (per edge kind)."""

    def __init__(self, graph: PoseGraph, kernels: RobustKernels,
                 weights: np.ndarray | None) -> None:
        self.graph, self.kernels = graph, kernels
        self.weights = None if weights is None else np.asarray(weights, float)

    def evaluate(self, errors: np.ndarray) -> tuple[float, np.ndarray | None]:
        """Return the objective and the IRLS weights (``None`` for plain least squares)."""
        s = weighted_squares(errors, self.graph.information)
        weights = self.weights
        if self.kernels.active:
            s, kernel_weights = self.kernels.cost_and_weight(s, self.graph.edge_kind)
            weights = kernel_weights if weights is None else weights * kernel_weights
        elif weights is not None:
            s = s * weights
        return float(np.sum(s)), weights


class Linearization:
    """The errors, objective and (on first use) normal equations of the graph at one estimate.

    A candidate estimate needs only its chi2; the Jacobians (2D, or with ``final``: recomputed,
    see :func:`~graph_slam_backend.solver.residuals.evaluate`), the gradient and ``H`` are
    built when an iteration or the convergence test asks for them.
    """

    def __init__(self, objective: Objective, pattern: SparsityPattern, poses: np.ndarray,
                 final: bool = False) -> None:
        self.poses = poses
        self._graph = objective.graph
        self.errors, self._jacobians = evaluate(self._graph, poses, jacobians=not final)
        self.chi2, self._weights = objective.evaluate(self.errors)
        self._pattern = pattern
        self._gradient: np.ndarray | None = None
        self._h_data: np.ndarray | None = None

    def _ab(self) -> tuple[np.ndarray, np.ndarray]:
        if self._jacobians is None:
            _, a, b = linearize(self._graph, self.poses)
            self._jacobians = (a, b)
        return self._jacobians

    def gradient(self) -> np.ndarray:
        """Return ``b`` over the free variables (computed on first use)."""
        if self._gradient is None:
            a, b = self._ab()
            self._gradient = gradient_values(self._pattern, a, b, self._graph.information,
                                             self.errors, self._weights)
        return self._gradient

    def system(self) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(H data, b)`` (computed on first use)."""
        if self._h_data is None:
            a, b = self._ab()
            self._h_data = hessian_values(self._pattern, a, b, self._graph.information,
                                          self._weights)
        return self._h_data, self.gradient()
