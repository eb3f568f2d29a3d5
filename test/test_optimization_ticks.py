"""Timer optimizations of the batch optimizer with per-tick limits, and the refinement after.

The incremental optimizer's ticks are tested in ``test_incremental_backend.py``.
"""

from __future__ import annotations

import math

import numpy as np

from graph_slam_backend.backend import Backend, run_optimization
from graph_slam_backend.geometry import pose_to_pose7
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.solver.residuals import chi2
from graph_slam_backend.solver.tick_budget import TimeBudget

COV = np.diag([1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-4]).tolist()
STEP_NS = 100_000_000


def _drifting_loop(backend: Backend, laps: float = 1.0, n: int = 60) -> None:
    """Odometry round a circle with a heading bias, closures back to the start."""
    stamps = [1_000_000_000 + k * STEP_NS for k in range(n)]
    true = [(5 * math.cos(2 * math.pi * laps * k / (n - 1)) - 5,
             5 * math.sin(2 * math.pi * laps * k / (n - 1)),
             2 * math.pi * laps * k / (n - 1) + math.pi / 2) for k in range(n)]
    drift = np.array(true)
    drift[:, 2] += np.linspace(0.0, 0.4, n)  # heading bias, integrated
    step = np.diff(drift[:, :2], axis=0)
    c, s = np.cos(np.linspace(0.0, 0.4, n)[1:]), np.sin(np.linspace(0.0, 0.4, n)[1:])
    rotated = np.stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]], 1)
    drift[1:, :2] = drift[0, :2] + np.cumsum(rotated, axis=0)
    for k in range(n):
        backend.add_odometry(stamps[k], pose_to_pose7(drift[k], 2), COV)
    for k in (0, 1, 2):  # the end of the lap is where the start was
        rel = pose_to_pose7(np.array([0.0, 0.0, 0.0]), 2)
        backend.add_loop_closure(stamps[k], stamps[n - 3 + k], rel, COV)


def _backend(**overrides) -> Backend:
    return Backend(BackendConfig(keyframe_distance=0.0, keyframe_angle=0.0,
                                 loop_closure_max_error=0.0, optimizer="batch", **overrides))


def _tick(backend: Backend, full: bool = False):
    snapshot = backend.prepare_optimization(full)
    return snapshot, backend.apply_optimization(snapshot, run_optimization(snapshot))


def test_a_tick_stops_at_its_iterations_and_the_next_one_refines():
    reference = _backend()
    _drifting_loop(reference)
    converged = reference.optimize_now()
    assert converged.status == "converged" and converged.iterations > 1

    backend = _backend(tick_max_iterations=1)
    _drifting_loop(backend)
    snapshot, first = _tick(backend)
    assert snapshot.tick and snapshot.solver_config.max_iterations == 1
    assert first.status == "max_iterations" and first.iterations < converged.iterations
    assert first.accepted and first.chi2_final < first.chi2_initial
    assert backend.needs_optimization  # nothing new, but the estimate is not converged
    snapshot, refined = _tick(backend)
    assert not snapshot.tick and refined.status == "converged"
    assert not backend.needs_optimization
    graph = backend.graph
    assert chi2(graph, graph.poses) == np.float64(refined.chi2_final)
    np.testing.assert_allclose(refined.chi2_final, converged.chi2_final, rtol=1e-6)
    np.testing.assert_allclose(backend.keyframe_poses(), reference.keyframe_poses(), atol=1e-6)


def test_a_forced_optimization_is_never_limited():
    backend = _backend(tick_max_iterations=1)
    _drifting_loop(backend)
    snapshot, summary = _tick(backend, full=True)
    assert not snapshot.tick and summary.status == "converged" and summary.iterations > 1
    assert not backend.needs_optimization


def test_a_tick_that_converges_within_its_limits_needs_no_refinement():
    backend = _backend(tick_max_iterations=50, tick_relative_tolerance=1e-9)
    _drifting_loop(backend)
    snapshot, summary = _tick(backend)
    assert snapshot.tick and summary.status == "converged"
    assert not backend.needs_optimization  # converged at the solver's own precision


def test_the_time_budget_stops_a_tick_after_one_iteration():
    backend = _backend(optimization_time_budget=1e-9)
    _drifting_loop(backend)
    snapshot, summary = _tick(backend)
    assert snapshot.tick and summary.status == "stopped"
    assert backend.needs_optimization
    _, refined = _tick(backend)
    assert refined.status == "converged"


class _FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_time_budget_predicts_the_next_iteration_from_the_longest():
    clock = _FakeClock()
    budget = TimeBudget(1.0, clock)
    poses = np.zeros((1, 3))
    clock.now = 0.3  # iteration 1 took 0.3 s: 0.3 + 0.3 <= 1
    assert budget(1, 1.0, poses) is False
    clock.now = 0.4  # 0.1 s; the longest is still 0.3: 0.4 + 0.3 <= 1
    assert budget(2, 1.0, poses) is False
    clock.now = 0.75  # 0.35 s: 0.75 + 0.35 > 1
    assert budget(3, 1.0, poses) is True and budget.exhausted
    assert TimeBudget(math.inf, clock)(1, 1.0, poses) is False


def test_new_closures_for_the_gate_lift_the_tick_limits():
    backend = Backend(BackendConfig(keyframe_distance=0.0, keyframe_angle=0.0,
                                    loop_closure_max_error=10.0, tick_max_iterations=1,
                                    optimizer="batch"))
    _drifting_loop(backend)
    snapshot, summary = _tick(backend)  # the gate judges the 3 closures: no iteration cap
    assert snapshot.tick and snapshot.solver_config.max_iterations > 1
    assert summary.status == "converged" and summary.accepted
    assert summary.closures_rejected == 0
    stamps = [1_000_000_000 + k * STEP_NS for k in range(60, 70)]
    for k, t in enumerate(stamps):  # odometry only: nothing to judge, the limits apply
        backend.add_odometry(t, pose_to_pose7(np.array([0.1 * k, 0.0, 0.0]), 2), COV)
    snapshot, _ = _tick(backend)
    assert snapshot.tick and snapshot.solver_config.max_iterations == 1


def test_a_looser_tick_tolerance_stops_sooner_and_the_refinement_reaches_batch_precision():
    reference = _backend()
    _drifting_loop(reference)
    converged = reference.optimize_now()
    backend = _backend(tick_relative_tolerance=0.5)
    _drifting_loop(backend)
    snapshot, tick = _tick(backend)
    assert snapshot.tick and snapshot.solver_config.relative_tolerance == 0.5
    assert tick.status == "converged" and tick.iterations < converged.iterations
    assert backend.needs_optimization  # converged to the tick's tolerance only
    snapshot, refined = _tick(backend)
    assert not snapshot.tick and snapshot.solver_config.relative_tolerance == 1e-9
    np.testing.assert_allclose(refined.chi2_final, converged.chi2_final, rtol=1e-9)
    assert not backend.needs_optimization
