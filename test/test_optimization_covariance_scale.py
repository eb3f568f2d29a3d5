"""The stream's covariance scale: measured at the optimum, taken by the gate and the kernels.

Unit checks of :class:`~graph_slam_backend.backend.optimization.covariance_scale.CovarianceScale`
on a
simulated graph at its optimum (its noise drawn from the stated information, so chi2 is
about its degrees of freedom), and a replay whose covariances state a third of the
errors: every true closure kept with the scale, not without it.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from graph_slam_backend.backend.counters import Counters
from graph_slam_backend.backend.optimization.covariance_scale import (
    MIN_DOF,
    PERSIST,
    CovarianceScale,
)
from graph_slam_backend.bags.replay.replay import replay
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag
from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2

SHIPPED = {f.name: f.default for f in dataclasses.fields(BackendConfig)
           if f.name.startswith(("loop_closure_", "odometry_kernel", "max_iterations"))}


def _scaled(graph: PoseGraph, factor: float, poses: np.ndarray | None = None) -> PoseGraph:
    """``graph`` with every edge's information times ``factor`` (at ``poses``)."""
    out = PoseGraph(graph.dim)
    out.add_poses(graph.poses if poses is None else poses)
    out.add_edges(graph.edge_i, graph.edge_j, graph.measurements,
                  graph.information * factor, graph.edge_kind)
    return out


@pytest.fixture(scope="module")
def optimum() -> PoseGraph:
    sim = simulate(SimulationConfig(scenario="manhattan", num_poses=400, seed=3))
    return _scaled(sim.graph, 1.0, optimize(sim.graph, SolverConfig()).poses)


def _measure(scale: CovarianceScale, graph: PoseGraph, times: int = PERSIST) -> None:
    for _ in range(times):
        scale.update(graph)


def _nu(graph: PoseGraph) -> int:
    return (graph.num_edges - graph.num_poses + 1) * graph.tangent_size


def test_stated_covariances_that_fit_are_taken_as_they_are(optimum):
    scale = CovarianceScale(Counters())
    assert 0.8 < chi2(optimum) / _nu(optimum) < 1.2  # the premise
    _measure(scale, optimum)
    assert scale.variance == 1.0 and scale.sigma == 1.0
    kernels = RobustKernels(loop_closure=RobustKernel("dcs", 10.0))
    assert scale.kernels(kernels) is kernels
    _measure(scale, _scaled(optimum, 0.25))  # underconfident: never stricter than stated
    assert scale.variance == 1.0


def test_overconfident_covariances_raise_the_scale_and_it_falls_back(optimum):
    counters = Counters()
    scale = CovarianceScale(counters)
    scale.update(_scaled(optimum, 4.0))  # sigmas stated at half the errors
    scale.update(_scaled(optimum, 4.0))
    assert scale.variance == 1.0  # not yet: a change must persist
    scale.update(_scaled(optimum, 4.0))
    level = 4.0 * chi2(optimum) / (_nu(optimum) + 3.0 * np.sqrt(2.0 * _nu(optimum)))
    assert scale.variance <= level < scale.variance * np.sqrt(2.0)  # a power of sqrt(2)
    steps = math.log(scale.variance, math.sqrt(2.0))
    assert abs(steps - round(steps)) < 1e-9 and 2.0 <= scale.variance <= 4.0
    kernels = scale.kernels(RobustKernels(odometry=RobustKernel("huber", 1.0),
                                          loop_closure=RobustKernel("dcs", 10.0)))
    assert kernels.loop_closure.width == pytest.approx(10.0 * scale.variance)  # phi: chi2
    assert kernels.odometry.width == pytest.approx(scale.sigma)  # Huber: its root
    taken = scale.variance
    _measure(scale, _scaled(optimum, 4.0 / 1.1))  # within the margin: kept
    assert scale.variance == taken
    _measure(scale, optimum, PERSIST - 1)
    scale.update(_scaled(optimum, 4.0))  # one high measure among them: kept
    assert scale.variance == taken
    _measure(scale, optimum)
    assert scale.variance == 1.0
    assert counters.values["covariance_scale_changes"] == 2


def test_one_estimate_far_above_its_optimum_does_not_raise_it(optimum):
    """A tick's estimate after a long loop can stand far above the optimum for a tick."""
    scale = CovarianceScale(Counters())
    _measure(scale, optimum, PERSIST - 1)
    scale.update(_scaled(optimum, 4.0))
    _measure(scale, optimum, PERSIST - 1)
    assert scale.variance == 1.0


def test_too_few_degrees_of_freedom_or_stated_leave_it_at_one(optimum):
    scale = CovarianceScale(Counters())
    small = PoseGraph(optimum.dim)
    small.add_poses(optimum.poses[:60])
    inside = (optimum.edge_i < 60) & (optimum.edge_j < 60)
    small.add_edges(optimum.edge_i[inside], optimum.edge_j[inside],
                    optimum.measurements[inside], 10.0 * optimum.information[inside],
                    optimum.edge_kind[inside])
    assert _nu(small) < MIN_DOF
    _measure(scale, small)
    assert scale.variance == 1.0
    scale.enabled = False  # loop_closure_covariance_scale: stated
    _measure(scale, _scaled(optimum, 10.0))
    assert scale.variance == 1.0


@pytest.mark.parametrize("setting", ["auto", "stated"])
def test_a_front_end_stating_a_third_of_its_errors_keeps_its_closures(setting, tmp_path):
    """manhattan, 450 poses, information 10x what the noise was drawn from, replayed with
    the shipped gate and kernels: with the scale every true closure but at most 1 % is kept
    and the map is the optimum's (297 of 297, ATE 1.01x); stated as they come, the gate and
    DCS lose closures and the map (284 of 297 kept, ATE 1.45x; on 600-pose streams 397-404
    of 422-441, ATE 1.3x on two seeds, ``bench/README.md``)."""
    graph, truth = simulate_source("manhattan", 450, seed=2)
    graph = _scaled(graph, 10.0)
    optimum_ate = absolute_trajectory_error(optimize(graph, SolverConfig()).poses,
                                            truth).translation.rmse
    made = write_bag(graph, tmp_path / "bag", MakeBagConfig(), truth)
    logging.disable(logging.WARNING)  # one warning per rejected closure
    try:
        result = replay(made.path, made.backend_config(
            **{**SHIPPED, "optimizer": "auto", "loop_closure_covariance_scale": setting}))
    finally:
        logging.disable(logging.NOTSET)
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    kept_graph = result.backend.graph
    kept = int((kept_graph.edge_kind == EdgeKind.LOOP_CLOSURE).sum())
    ate = absolute_trajectory_error(result.optimized, truth).translation.rmse
    good = kept >= 0.99 * loops.sum() and ate <= 1.05 * optimum_ate
    assert good == (setting == "auto"), (kept, int(loops.sum()), ate / optimum_ate)
    if setting == "auto":
        assert result.backend.counters.get("covariance_scale_changes", 0) >= 1
