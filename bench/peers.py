"""Adapters that run peer pose-graph optimizers (g2o, GTSAM) on a .g2o file.

Each adapter loads the file with the peer's own loader, sets the gauge (vertex 0),
runs the peer's optimizer under a stopping rule equivalent to ours (relative chi2
decrease below ``rel_tol``, at most ``max_iterations`` iterations) and returns a
:class:`PeerResult` with the timing of the optimization alone (loading and result
extraction are excluded) and the final estimate in our pose convention, so the caller
can evaluate it with ``graph_slam_backend.solver.residuals.chi2``.

This module is benchmark harness code only; it is not imported by the package or the
test suite.
"""

from __future__ import annotations

import importlib.metadata
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Standard deviation of the prior that GTSAM puts on vertex 0 (per tangent component).
GTSAM_PRIOR_SIGMA = 1e-6

#: Absolute error tolerance for GTSAM (its error is 0.5 * chi2); small so that only the
#: relative rule is in effect.
GTSAM_ABSOLUTE_TOL = 1e-12


@dataclass
class PeerResult:
    """Outcome of one peer optimization run (bench_datasets also reports ours in it).

    Attributes
    ----------
    solver : str
        Short name, e.g. ``"g2o-gn"``, ``"gtsam-gn"``, ``"gtsam-lm"``.
    time_s : float
        Wall time of the optimization alone (seconds).
    iterations : int
        Iterations as counted by the peer.
    chi2_initial : float
        The peer's own chi2 of the initial estimate.
    chi2_final : float
        The peer's own chi2 of the final estimate.
    status : str
        ``"converged"``, ``"max_iterations"``, ``"error_increased"`` or ``"failed"``.
    vertex_ids : numpy.ndarray or None
        (N,) int vertex ids, in the same order as ``poses``; None when ``poses`` are
        already in the internal order of our graph (our own optimizer's result).
    poses : numpy.ndarray
        (N, 3) or (N, 7) final estimate in our convention.
    chi2_history : list of float
        The peer's chi2 after each iteration (may be empty).
    detail : str
        How the peer was set up (algorithm, linear solver), for the table.
    notes : str
        Free-form remarks (e.g. the prior's contribution to GTSAM's chi2).
    """

    solver: str
    time_s: float
    iterations: int
    chi2_initial: float
    chi2_final: float
    status: str
    vertex_ids: np.ndarray | None
    poses: np.ndarray
    chi2_history: list[float] = field(default_factory=list)
    detail: str = ""
    notes: str = ""

    @property
    def converged(self) -> bool:
        """Whether the peer stopped on its convergence rule."""
        return self.status == "converged"


def file_is_3d(path: str | Path) -> bool:
    """Tell whether a .g2o file holds 3D poses.

    Parameters
    ----------
    path : str or Path
        The .g2o file.

    Returns
    -------
    bool
        True if the first vertex line is ``VERTEX_SE3:QUAT``.
    """
    with open(path, encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VERTEX_SE3"):
                return True
            if line.startswith("VERTEX_SE2"):
                return False
    raise ValueError(f"{path}: no VERTEX_SE2 or VERTEX_SE3:QUAT line")


def package_version(dist: str) -> str | None:
    """Installed version of a distribution, or None if it is not installed."""
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (theta + np.pi) % (2.0 * np.pi) - np.pi


# --------------------------------------------------------------------------------------
# g2o (PyPI g2opy)
# --------------------------------------------------------------------------------------


def _g2o_optimizer(is3d: bool):  # noqa: ANN202 - g2opy type
    """Build a g2o SparseOptimizer with Gauss-Newton and the sparse Cholesky solver.

    g2opy 2.3.0 has no CHOLMOD/CSparse linear solver; ``LinearSolverEigen*`` is Eigen's
    sparse Cholesky (SimplicialLLT with AMD ordering on the block structure), the best
    direct solver available. The fixed-size block solvers (SE2: 3x3, SE3: 6x6 pose blocks)
    are used rather than the dynamic ``BlockSolverX``.
    """
    import g2opy

    if is3d:
        block = g2opy.BlockSolverSE3(g2opy.LinearSolverEigenSE3())
    else:
        block = g2opy.BlockSolverSE2(g2opy.LinearSolverEigenSE2())
    opt = g2opy.SparseOptimizer()
    opt.set_algorithm(g2opy.OptimizationAlgorithmGaussNewton(block))
    return opt


def _g2o_estimates(opt, is3d: bool) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Extract (vertex_ids, poses) from a g2o optimizer, sorted by vertex id."""
    vertices = opt.vertices()
    ids = np.array(sorted(vertices.keys()), dtype=np.int64)
    width = 7 if is3d else 3
    poses = np.empty((ids.size, width))
    for row, vid in enumerate(ids):
        poses[row] = np.asarray(vertices[int(vid)].get_estimate_data(), dtype=float)
    if not is3d:
        poses[:, 2] = _wrap_angle(poses[:, 2])
    return ids, poses


def run_g2o(
    path: str | Path,
    max_iterations: int = 100,
    rel_tol: float = 1e-6,
    history: bool = False,
) -> PeerResult:
    """Run g2o Gauss-Newton on a .g2o file, vertex 0 fixed.

    Stopping rule: g2o's ``SparseOptimizerTerminateAction`` as a post-iteration action,
    with gain threshold ``rel_tol`` and ``max_iterations``. After every iteration it
    recomputes the chi2 and stops when ``0 <= (chi2_prev - chi2) / chi2 < rel_tol``,
    where ``chi2_prev`` is the chi2 after the previous iteration (the first iteration is
    never tested). ``optimize(max_iterations)`` is called once, so the sparsity structure
    and the symbolic factorization are built once.

    Parameters
    ----------
    path : str or Path
        The .g2o file (loaded with ``SparseOptimizer.load``).
    max_iterations : int
        Upper bound on iterations.
    rel_tol : float
        Gain threshold of the terminate action.
    history : bool
        Record g2o batch statistics (chi2 per iteration). This adds one error
        evaluation per iteration inside the timed region, so keep it off for timing.

    Returns
    -------
    PeerResult
        Timing covers ``initialize_optimization`` and ``optimize``.
    """
    import g2opy

    is3d = file_is_3d(path)
    opt = _g2o_optimizer(is3d)
    if not opt.load(str(path)):
        raise RuntimeError(f"g2o could not load {path}")
    opt.vertex(0).set_fixed(True)
    opt.initialize_optimization()
    opt.compute_active_errors()
    chi2_initial = float(opt.chi2())

    terminate = g2opy.SparseOptimizerTerminateAction()
    terminate.set_gain_threshold(rel_tol)
    terminate.set_max_iterations(max_iterations)
    opt.add_post_iteration_action(terminate)
    opt.set_compute_batch_statistics(history)

    start = time.perf_counter()
    opt.initialize_optimization()
    iterations = int(opt.optimize(max_iterations))
    elapsed = time.perf_counter() - start

    opt.compute_active_errors()
    chi2_final = float(opt.chi2())
    chi2_history = []
    if history:
        chi2_history = [float(s.chi2) for s in opt.batch_statistics() if s.iteration >= 0]
    if iterations == 0 or not math.isfinite(chi2_final):
        status = "failed"
    elif iterations >= max_iterations:
        status = "max_iterations"
    else:
        status = "converged"
    ids, poses = _g2o_estimates(opt, is3d)
    opt.clear()
    return PeerResult(
        solver="g2o-gn",
        time_s=elapsed,
        iterations=iterations,
        chi2_initial=chi2_initial,
        chi2_final=chi2_final,
        status=status,
        vertex_ids=ids,
        poses=poses,
        chi2_history=chi2_history,
        detail="GN, Eigen sparse LLT (AMD), vertex 0 fixed",
    )


# --------------------------------------------------------------------------------------
# GTSAM
# --------------------------------------------------------------------------------------


def _gtsam_load(path: str | Path, is3d: bool):  # noqa: ANN202 - gtsam types
    """Load a .g2o file with ``gtsam.readG2o`` and add a tight prior on vertex 0."""
    import gtsam

    graph, initial = gtsam.readG2o(str(path), is3d)
    if is3d:
        noise = gtsam.noiseModel.Isotropic.Sigma(6, GTSAM_PRIOR_SIGMA)
        prior = gtsam.PriorFactorPose3(0, initial.atPose3(0), noise)
    else:
        noise = gtsam.noiseModel.Isotropic.Sigma(3, GTSAM_PRIOR_SIGMA)
        prior = gtsam.PriorFactorPose2(0, initial.atPose2(0), noise)
    graph.add(prior)
    return graph, initial, prior


def _gtsam_estimates(values, is3d: bool) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Extract (vertex_ids, poses) from GTSAM Values in our convention."""
    import gtsam
    from scipy.spatial.transform import Rotation

    ids = np.array(list(values.keys()), dtype=np.int64)
    if is3d:
        raw = gtsam.utilities.extractPose3(values)  # (N, 12): R row-major, then t
        quat = Rotation.from_matrix(raw[:, :9].reshape(-1, 3, 3)).as_quat()  # x y z w
        poses = np.concatenate([raw[:, 9:12], quat], axis=1)
    else:
        poses = np.array(gtsam.utilities.extractPose2(values), dtype=float)
        poses[:, 2] = _wrap_angle(poses[:, 2])
    if poses.shape[0] != ids.size:
        raise RuntimeError("GTSAM values hold poses of mixed types")
    order = np.argsort(ids, kind="stable")
    return ids[order], poses[order]


def _gtsam_params(method: str, max_iterations: int, rel_tol: float):  # noqa: ANN202
    """Nonlinear optimizer parameters with our stopping rule."""
    import gtsam

    params = gtsam.GaussNewtonParams() if method == "gn" else gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(rel_tol)
    params.setAbsoluteErrorTol(GTSAM_ABSOLUTE_TOL)
    params.setMaxIterations(max_iterations)
    return params


def _gtsam_status(
    iterations: int, max_iterations: int, chi2_final: float, history: list[tuple[float, float]]
) -> str:
    """Classify how a GTSAM run ended.

    GTSAM reports every stop below ``maxIterations`` alike; the last (error before,
    error after) pair of the iteration hook tells them apart: an increase (GN keeps the
    worse estimate and stops) or no change at all (LM gave up at its largest lambda).
    """
    if not math.isfinite(chi2_final):
        return "failed"
    if not history:
        return "stalled"
    before, after = history[-1]
    if after > before:
        return "error_increased"
    if after == before:
        return "stalled"
    if iterations >= max_iterations:
        return "max_iterations"
    return "converged"


def run_gtsam(
    path: str | Path,
    method: str = "gn",
    max_iterations: int = 100,
    rel_tol: float = 1e-6,
) -> PeerResult:
    """Run GTSAM Gauss-Newton (``method="gn"``) or Levenberg-Marquardt (``"lm"``).

    The graph comes from ``gtsam.readG2o``; a ``PriorFactorPose2/3`` with isotropic
    sigma :data:`GTSAM_PRIOR_SIGMA` holds vertex 0 at its initial value. Stopping rule:
    GTSAM's own ``checkConvergence`` with ``relativeErrorTol=rel_tol``,
    ``absoluteErrorTol=GTSAM_ABSOLUTE_TOL``, ``errorTol=0``, ``maxIterations``; it stops
    when ``(error_before - error_after) / error_before <= rel_tol`` for one iteration
    (this includes an error increase: GN then keeps the worse estimate). All other
    parameters are GTSAM defaults (multifrontal Cholesky, COLAMD ordering; LM: initial
    lambda 1e-5, factor 10).

    Parameters
    ----------
    path : str or Path
        The .g2o file.
    method : {"gn", "lm"}
        Which optimizer.
    max_iterations : int
        Upper bound on (outer) iterations.
    rel_tol : float
        Relative error decrease tolerance.

    Returns
    -------
    PeerResult
        Timing covers optimizer construction and ``optimize()``. ``chi2_*`` is
        ``2 * graph.error`` including the prior (the prior's share is in ``notes``).
    """
    import gtsam

    if method not in ("gn", "lm"):
        raise ValueError(f"unknown GTSAM method {method!r}")
    is3d = file_is_3d(path)
    graph, initial, prior = _gtsam_load(path, is3d)
    params = _gtsam_params(method, max_iterations, rel_tol)
    steps: list[tuple[float, float]] = []
    params.iterationHook = lambda _it, before, after: steps.append((before, after))
    chi2_initial = 2.0 * graph.error(initial)

    cls = gtsam.GaussNewtonOptimizer if method == "gn" else gtsam.LevenbergMarquardtOptimizer
    start = time.perf_counter()
    optimizer = cls(graph, initial, params)
    result = optimizer.optimize()
    elapsed = time.perf_counter() - start

    iterations = int(optimizer.iterations())
    chi2_final = 2.0 * graph.error(result)
    prior_chi2 = 2.0 * prior.error(result)
    ids, poses = _gtsam_estimates(result, is3d)
    return PeerResult(
        solver=f"gtsam-{method}",
        time_s=elapsed,
        iterations=iterations,
        chi2_initial=chi2_initial,
        chi2_final=chi2_final,
        status=_gtsam_status(iterations, max_iterations, chi2_final, steps),
        vertex_ids=ids,
        poses=poses,
        chi2_history=[2.0 * after for _before, after in steps],
        detail=f"{method.upper()}, multifrontal Cholesky (COLAMD), prior on vertex 0",
        notes=f"prior chi2 {prior_chi2:.3g}",
    )


#: Peer runners by solver name.
PEERS = {
    "g2o-gn": lambda path, max_it, tol: run_g2o(path, max_it, tol),
    "gtsam-gn": lambda path, max_it, tol: run_gtsam(path, "gn", max_it, tol),
    "gtsam-lm": lambda path, max_it, tol: run_gtsam(path, "lm", max_it, tol),
}
