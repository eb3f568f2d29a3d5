"""Gauss-Newton with a damped (Levenberg-Marquardt) fallback, over the sparse normal equations.

The result is an :class:`OptimizationResult` with a status and a chi2 history, in the manner of
``scipy.optimize``. Stopping rules, checked after every accepted step:

* ``converged``: the relative chi2 decrease of the step, actual or predicted by the linear
  model, fell below ``relative_tolerance``; or chi2 fell below ``absolute_tolerance``; or the
  largest step component fell below ``step_tolerance``; or LM's damping grew past
  ``max_damping`` without finding a decrease (nothing left to gain at this precision); or,
  after a Gauss-Newton step that lowered chi2 by less than ``NEAR_CONVERGENCE`` (1e-2)
  relative, the next step solved with the previous factorization predicts a decrease below
  ``relative_tolerance`` (that step is then taken when it lowers chi2, and no factorization
  is spent only to confirm convergence).
* ``max_iterations``: the iteration budget ran out first.
* ``stopped``: the callback returned ``True``.
* ``failed``: the linear system could not be solved or the step was not finite. The returned
  poses are then the last good estimate (never a non-finite one).

``algorithm="gn"`` takes every Gauss-Newton step, as g2o's GN does; ``"lm"`` damps from the
start; ``"auto"`` (default) takes Gauss-Newton steps, and when they increase chi2 (beyond one
tentative climb, see :attr:`SolverConfig.gn_increase_limit`) restores the best estimate and
continues with LM. The returned estimate is always the best one seen.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.factor_linearization import FactorProblem
from graph_slam_backend.solver.initialization import (
    PlanarStage,
    SpatialStage,
    chordal_initialization,
    chordal_stage,
)
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.linear_solvers import NotPositiveDefiniteError, make_linear_solver
from graph_slam_backend.solver.linear_system import (
    BlockStructure,
    SparsityPattern,
    block_structure,
    expand_pattern,
    expand_step,
)
from graph_slam_backend.solver.linearization import Linearization, Objective
from graph_slam_backend.solver.ordering import expand_ordering, node_ordering
from graph_slam_backend.solver.residuals import retract

_NEGATIVE_CHI2 = ("chi2 became negative: an information matrix is not positive semi-definite, "
                  "so the problem has no minimum")

Callback = Callable[[int, float, np.ndarray], bool | None]

NEAR_CONVERGENCE = 1e-2
"""Relative chi2 decrease below which a step is followed by the convergence test that predicts
the next decrease with the previous factorization (see ``_next_decrease_negligible``)."""


@dataclass
class SolverConfig:
    """Settings of :func:`optimize`.

    Attributes
    ----------
    algorithm : str
        ``"auto"`` (GN, LM after the first increase), ``"gn"`` or ``"lm"``.
    max_iterations : int
        Iteration budget (linear solves).
    relative_tolerance : float
        Stop when a step lowers chi2 by less than this fraction (actual or predicted).
    absolute_tolerance : float
        Stop when chi2 is below this.
    step_tolerance : float
        Stop when the largest step component is below this.
    initialization : str
        ``"chordal"`` (use the chordal estimate when its chi2 is lower than the given
        estimate's) or ``"none"`` (start from the graph's poses: warm start).
    consistent_chi2_per_residual : float
        The chordal initialization is skipped when the given estimate's chi2 per residual
        component is at most this: such an estimate already fits the measurements, and there
        is nothing for a global initialization to repair.
    linear_solver : str
        ``"auto"``, ``"scipy"`` or ``"cholmod"``
        (see :mod:`graph_slam_backend.solver.linear_solvers`).
    initial_damping : float
        LM's first damping factor ``lambda``; the damped system is
        ``H + lambda diag(H)`` (Marquardt's scale-free form).
    max_damping : float
        LM gives up increasing ``lambda`` past this value.
    gn_increase_limit : int
        With ``"auto"``: how many chi2-raising Gauss-Newton steps in a row are taken
        tentatively before falling back to LM from the best estimate.
    gn_increase_factor : float
        With ``"auto"``: a Gauss-Newton step that raises chi2 above this multiple of the best
        chi2 falls back to LM at once.
    kernels : RobustKernels
        Robust kernels per edge kind (default: none, plain least squares).
    callback : callable, optional
        ``callback(iteration, chi2, poses)`` after every iteration; return ``True`` to stop.

    """

    algorithm: str = "auto"
    max_iterations: int = 100
    relative_tolerance: float = 1e-9
    absolute_tolerance: float = 1e-12
    step_tolerance: float = 1e-12
    initialization: str = "chordal"
    consistent_chi2_per_residual: float = 10.0
    linear_solver: str = "auto"
    initial_damping: float = 1e-5
    max_damping: float = 1e10
    gn_increase_limit: int = 2
    gn_increase_factor: float = 10.0
    kernels: RobustKernels = field(default_factory=RobustKernels)
    callback: Callback | None = None

    def __post_init__(self) -> None:
        """Validate the settings."""
        if self.algorithm not in ("auto", "gn", "lm"):
            raise ValueError(f"algorithm must be auto, gn or lm, got {self.algorithm!r}")
        if self.initialization not in ("chordal", "none"):
            raise ValueError(f"initialization must be chordal or none, got "
                             f"{self.initialization!r}")
        if self.max_iterations < 0:
            raise ValueError("max_iterations must be >= 0")
        for name in ("relative_tolerance", "absolute_tolerance", "step_tolerance",
                     "initial_damping", "max_damping", "consistent_chi2_per_residual"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0")


@dataclass
class OptimizationResult:
    """Outcome of :func:`optimize`.

    Attributes
    ----------
    poses : np.ndarray
        The estimate, shape ``(N, pose_size)``; the graph itself is not modified.
    status : str
        ``"converged"``, ``"max_iterations"``, ``"stopped"`` or ``"failed"``.
    message : str
        Why it stopped, in words.
    iterations : int
        Linear solves performed (rejected LM steps included).
    chi2_initial : float
        chi2 of the graph's estimate before anything ran.
    chi2_final : float
        chi2 of :attr:`poses`.
    chi2_history : list of float
        chi2 at the start of iterating (after initialization) and after every iteration.
    time_s : float
        Wall time of the optimization (initialization included).
    initialization : str
        ``"chordal"`` if the chordal estimate was used, else ``"none"``.
    algorithm : str
        ``"gn"`` or ``"lm"``: what the last iteration used.
    linear_solver : str
        Which sparse solver ran.
    points : np.ndarray, optional
        The point estimate ``(L, dim)`` of a :class:`FactorGraph` (``None`` for a pose graph).
    undetermined_points : int
        Points the observations cannot determine, held at their initial estimate.

    """

    poses: np.ndarray
    status: str
    message: str
    iterations: int
    chi2_initial: float
    chi2_final: float
    chi2_history: list[float] = field(default_factory=list)
    time_s: float = 0.0
    initialization: str = "none"
    algorithm: str = "gn"
    linear_solver: str = "scipy"
    points: np.ndarray | None = None
    undetermined_points: int = 0

    @property
    def success(self) -> bool:
        """Whether the optimization converged."""
        return self.status == "converged"


def gauge_fixed(graph: PoseGraph) -> np.ndarray:
    """Return the poses to hold fixed: the graph's own, or the first pose when none is."""
    fixed = graph.fixed.copy()
    if graph.num_poses and not fixed.any():
        fixed[0] = True
    return fixed


@dataclass
class _Structure:
    """What one graph structure fixes: the gauge, the blocks, the ordering, the pattern."""

    key: tuple
    fixed: np.ndarray
    blocks: BlockStructure
    order: np.ndarray
    pattern: SparsityPattern
    init_stage: SpatialStage | PlanarStage | None = None


class Optimizer:
    """An optimizer that keeps its sparse structure while the graph structure stays the same.

    As in g2o, the sparsity pattern of ``H`` and the symbolic factorization are computed once
    per graph structure (edges and fixed poses); later calls on a graph with the same
    structure, e.g. the stages of graduated non-convexity or repeated runs on a growing
    graph between keyframes, only refill values.

    Parameters
    ----------
    config : SolverConfig, optional
        Settings used by every call.

    """

    def __init__(self, config: SolverConfig | None = None) -> None:
        self.config = config or SolverConfig()
        self._cached: _Structure | None = None
        self._solver = make_linear_solver(self.config.linear_solver)
        self._init_solver = make_linear_solver(self.config.linear_solver)

    def _structure(self, graph: PoseGraph) -> _Structure:
        """Return the structure of ``graph``, computing it (and the analysis) when new.

        One fill-reducing order of the poses serves the Gauss-Newton system and the chordal
        stages, expanded to each one's variables (:mod:`graph_slam_backend.solver.ordering`).
        """
        fixed = gauge_fixed(graph)
        ij = np.stack([graph.edge_i, graph.edge_j], 1)
        key = (graph.dim, graph.num_poses, hash(ij.tobytes()), hash(fixed.tobytes()))
        if self._cached is None or key != self._cached.key:
            blocks = block_structure(graph.edge_i, graph.edge_j, fixed)
            order = node_ordering(blocks)
            pattern = expand_pattern(blocks, graph.tangent_size)
            self._solver.analyze(pattern, expand_ordering(order, graph.tangent_size))
            self._cached = _Structure(key, fixed, blocks, order, pattern)
        return self._cached

    def _optimize_factors(self, graph: FactorGraph, edge_weights: np.ndarray | None,
                          config: SolverConfig, prior_weights: tuple) -> OptimizationResult:
        """Optimize a graph with points or priors: the same iterations, its own system.

        The structure is built for this call (the caller's estimate starts it; no chordal
        initialization, which knows only pose-pose edges).
        """
        start = time.perf_counter()
        problem = FactorProblem.build(graph, Objective(graph.poses, config.kernels,
                                                       edge_weights), prior_weights)
        self._solver.analyze(problem.pattern, problem.ordering, supernodal=None)
        current = problem.start()
        run = _Iterations(problem.objective, problem.pattern, self._solver, config, problem)
        status, message = run.iterate(current)
        best = run.best
        return OptimizationResult(
            poses=best.poses, status=status, message=message, iterations=run.iterations,
            chi2_initial=current.chi2, chi2_final=best.chi2, chi2_history=run.history,
            time_s=time.perf_counter() - start, algorithm="lm" if run.damped else "gn",
            linear_solver=self._solver.name, points=best.points,
            undetermined_points=problem.undetermined)

    def _chordal_guess(self, graph: PoseGraph, structure: _Structure) -> np.ndarray | None:
        """Return the chordal estimate (``None`` when its linear systems are singular)."""
        try:
            if structure.init_stage is None:
                structure.init_stage = chordal_stage(graph, structure.fixed, self._init_solver,
                                                     structure.blocks, structure.order)
            return chordal_initialization(graph, structure.fixed, self._init_solver,
                                          structure.init_stage)
        except NotPositiveDefiniteError:
            return None

    def optimize(self, graph: PoseGraph | FactorGraph, edge_weights: np.ndarray | None = None,
                 config: SolverConfig | None = None, prior_weights: tuple = (None, None)
                 ) -> OptimizationResult:
        """Optimize ``graph`` (see :func:`optimize`); ``config`` overrides this one's.

        ``prior_weights``: fixed weights of a factor graph's pose and position priors.
        """
        config = config or self.config
        if isinstance(graph, FactorGraph):
            if not graph.pose_only:
                return self._optimize_factors(graph, edge_weights, config, prior_weights)
            result = self.optimize(graph.poses, edge_weights, config)
            result.points = graph.points.copy()
            return result
        start = time.perf_counter()
        structure = self._structure(graph)
        pattern = structure.pattern
        objective = Objective(graph, config.kernels, edge_weights)
        current = Linearization(objective, pattern, graph.poses.copy())
        chi2_initial = current.chi2
        used_init = "none"
        consistent = chi2_initial <= config.consistent_chi2_per_residual * max(
            graph.num_edges * graph.tangent_size, 1)
        if (config.initialization == "chordal" and graph.num_edges and np.isfinite(chi2_initial)
                and not consistent):
            guess = self._chordal_guess(graph, structure)
            if guess is not None and np.all(np.isfinite(guess)):
                candidate = Linearization(objective, pattern, guess)
                if candidate.chi2 < current.chi2:
                    current, used_init = candidate, "chordal"
        run = _Iterations(objective, pattern, self._solver, config)
        status, message = run.iterate(current)
        best = run.best
        return OptimizationResult(
            poses=best.poses, status=status, message=message, iterations=run.iterations,
            chi2_initial=chi2_initial, chi2_final=best.chi2, chi2_history=run.history,
            time_s=time.perf_counter() - start, initialization=used_init,
            algorithm="lm" if run.damped else "gn", linear_solver=self._solver.name)


def optimize(graph: PoseGraph | FactorGraph, config: SolverConfig | None = None,
             edge_weights: np.ndarray | None = None) -> OptimizationResult:
    """Minimize ``chi2 = sum e^T Omega e`` over the poses (and points) of a graph.

    A :class:`FactorGraph` with points or priors adds their factors to the same system
    (:mod:`graph_slam_backend.solver.factor_linearization`) and runs the same iterations;
    ``edge_weights`` and robust kernels then apply to its pose-pose edges.

    With robust kernels in ``config.kernels`` the sum is of ``rho(e^T Omega e)``; with
    ``edge_weights`` every term is multiplied by its edge's fixed weight (graduated
    non-convexity uses this).

    Parameters
    ----------
    graph : PoseGraph or FactorGraph
        The graph; its poses (and points) are the initial estimate. It is not modified.
    config : SolverConfig, optional
        Settings; the defaults suit batch optimization of a g2o file.
    edge_weights : np.ndarray, optional
        Non-negative weight per edge, shape ``(M,)``.

    Returns
    -------
    OptimizationResult
        The estimate and how it was reached.

    """
    return Optimizer(config).optimize(graph, edge_weights)


class _Iterations:
    """The iteration loop of :func:`optimize`, with its state."""

    def __init__(self, objective: Objective, pattern: SparsityPattern, solver,
                 config: SolverConfig, problem: FactorProblem | None = None) -> None:
        self.objective, self.pattern, self.solver, self.config = objective, pattern, solver, config
        self.problem = problem
        self.graph = objective.graph
        self.damped = config.algorithm == "lm"
        self.damping = 0.0
        self.nu = 2.0
        self.iterations = 0
        self.history: list[float] = []
        self.current: Linearization | None = None
        self.best: Linearization | None = None
        self.increases = 0

    def _candidate(self, old: Linearization, dx: np.ndarray, final: bool = False
                   ) -> Linearization:
        """Return the linearization after the step ``dx`` from ``old``."""
        if self.problem is not None:
            return self.problem.candidate(old, dx, final)
        increments = expand_step(self.pattern, dx, self.graph.num_poses)
        return Linearization(self.objective, self.pattern,
                             retract(self.graph.dim, old.poses, increments), final=final)

    def _step(self, h_data: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """Solve ``(H + damping I) dx = -b``."""
        if self.damping:
            h_data = h_data.copy()
            diag = h_data[self.pattern.diagonal_position]
            h_data[self.pattern.diagonal_position] += self.damping * self._scaling(diag)
        self.solver.factorize(h_data)
        return self.solver.solve(-grad)

    @staticmethod
    def _scaling(diag: np.ndarray) -> np.ndarray:
        """Marquardt's scaling: damp each variable by its own curvature (floored)."""
        return np.maximum(diag, 1e-12 * float(diag.max()) if diag.size else 0.0)

    def _start_damping(self) -> None:
        self.damped = True
        self.damping = self.config.initial_damping
        self.nu = 2.0

    def iterate(self, current: Linearization) -> tuple[str, str]:
        """Run until a stopping rule holds; return ``(status, message)``."""
        cfg = self.config
        self.current = self.best = current
        self.history.append(current.chi2)
        if not np.isfinite(current.chi2):
            return "failed", "the initial estimate has a non-finite chi2"
        if current.chi2 < 0.0:
            return "failed", _NEGATIVE_CHI2
        if self.pattern.num_vars == 0 or current.chi2 <= cfg.absolute_tolerance:
            return "converged", "nothing to optimize"
        if self.damped:
            self._start_damping()
        while self.iterations < cfg.max_iterations:
            h_data, grad = self.current.system()
            try:
                dx = self._step(h_data, grad)
            except NotPositiveDefiniteError as exc:
                if cfg.algorithm == "gn":
                    return "failed", f"linear system not positive definite: {exc}"
                if not self.damped:
                    self._start_damping()
                else:
                    self.damping *= self.nu
                    self.nu *= 2.0
                self.iterations += 1
                continue
            self.iterations += 1
            if not np.all(np.isfinite(dx)):
                return "failed", "the step is not finite"
            verdict = self._try_step(dx, grad)
            if verdict is not None:
                return verdict
        return "max_iterations", f"stopped after {cfg.max_iterations} iterations"

    def _try_step(self, dx: np.ndarray, grad: np.ndarray) -> tuple[str, str] | None:
        """Evaluate a step, accept or reject it, and check the stopping rules."""
        cfg = self.config
        old = self.current
        candidate = self._candidate(old, dx)
        predicted = float(-grad @ dx)
        if self.damping:
            diag = old.system()[0][self.pattern.diagonal_position]
            predicted += self.damping * float(dx @ (self._scaling(diag) * dx))
        actual = old.chi2 - candidate.chi2
        if candidate.chi2 < 0.0:
            return "failed", _NEGATIVE_CHI2
        finite = bool(np.isfinite(candidate.chi2))
        accept, tentative = self._judge(candidate, finite)
        if self.damped:
            self._update_damping(accept, actual, predicted)
        if accept:
            self.current = candidate
            if candidate.chi2 <= self.best.chi2:
                self.best = candidate
        self.history.append(self.current.chi2)
        if cfg.callback is not None and cfg.callback(self.iterations, self.current.chi2,
                                                     self.current.poses):
            return "stopped", "the callback asked to stop"
        if not finite and cfg.algorithm == "gn":
            return "failed", "the Gauss-Newton step gave a non-finite chi2"
        if self.damped and self.damping > cfg.max_damping:
            return "converged", "no decrease found even with large damping"
        if not accept or tentative:
            return None
        return self._converged(old.chi2, actual, predicted, dx)

    def _judge(self, candidate: Linearization, finite: bool) -> tuple[bool, bool]:
        """Return ``(accept, tentative)`` for a candidate step.

        ``gn`` accepts every finite step. ``lm`` accepts decreases. ``auto`` accepts Gauss-Newton
        steps that lower chi2; a step that raises it is taken tentatively (Gauss-Newton often
        climbs once on the way into the basin) up to ``gn_increase_limit`` times in a row while
        chi2 stays within ``gn_increase_factor`` of the best; otherwise the best estimate is
        restored and the damped (LM) iterations take over.
        """
        cfg = self.config
        if cfg.algorithm == "gn":
            return finite, False
        if self.damped:
            return finite and candidate.chi2 <= self.current.chi2, False
        if finite and candidate.chi2 <= self.best.chi2:
            self.increases = 0
            return True, False
        if (finite and self.increases < cfg.gn_increase_limit
                and candidate.chi2 <= cfg.gn_increase_factor * self.best.chi2):
            self.increases += 1
            return True, True
        self.current = self.best
        self._start_damping()
        return False, False

    def _converged(self, chi2_old: float, actual: float, predicted: float, dx: np.ndarray
                   ) -> tuple[str, str] | None:
        cfg = self.config
        if self.current.chi2 <= cfg.absolute_tolerance:
            return "converged", "chi2 below absolute_tolerance"
        rel = cfg.relative_tolerance * chi2_old
        if abs(actual) <= rel or 0.0 <= predicted <= rel:
            return "converged", "relative chi2 decrease below relative_tolerance"
        if float(np.max(np.abs(dx))) <= cfg.step_tolerance:
            return "converged", "step below step_tolerance"
        if self._next_decrease_negligible(chi2_old, actual):
            return "converged", "predicted decrease of the next step below relative_tolerance"
        return None

    def _next_decrease_negligible(self, chi2_old: float, actual: float) -> bool:
        """Tell whether the next Gauss-Newton step would lower chi2 by less than the tolerance.

        Checked only near convergence (the step just taken lowered chi2 by less than
        :data:`NEAR_CONVERGENCE` relative) and after an undamped step: the new gradient is
        solved with the factorization of the previous ``H``, which near the optimum predicts
        the next decrease ``-b^T dx`` as well as a new one would, for one solve instead of a
        fill, a factorization and a solve that only confirm convergence. When the prediction
        is below the tolerance, that step is still taken if it lowers chi2 (one error
        evaluation): the estimate returned is then as refined as after the confirming step.
        """
        if self.damping or not 0.0 <= actual <= NEAR_CONVERGENCE * chi2_old:
            return False
        grad = self.current.gradient()
        dx = self.solver.solve(-grad)
        self.iterations += 1
        predicted = float(-grad @ dx)
        if not 0.0 <= predicted <= self.config.relative_tolerance * self.current.chi2:
            return False
        if np.all(np.isfinite(dx)):
            polished = self._candidate(self.current, dx, final=True)
            if polished.chi2 <= self.current.chi2:
                self.current = self.best = polished
        self.history.append(self.current.chi2)
        return True

    def _update_damping(self, accepted: bool, actual: float, predicted: float) -> None:
        """Nielsen's rule: shrink on a good step, grow geometrically on a rejected one."""
        if accepted and predicted > 0.0:
            rho = actual / predicted
            self.damping *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            self.nu = 2.0
        elif not accepted:
            self.damping *= self.nu
            self.nu *= 2.0
