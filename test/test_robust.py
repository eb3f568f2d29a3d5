"""Robust kernels and graduated non-convexity against wrong loop closures."""

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, add_wrong_closures, simulate
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels, RobustPipelineConfig
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.robust_pipeline import optimize_robust


def ate(poses, truth):
    """Position RMSE; both trajectories share the gauge (pose 0), so no alignment is needed."""
    k = 3 if poses.shape[1] == 7 else 2
    return float(np.sqrt(np.mean(np.sum((poses[:, :k] - truth[:, :k]) ** 2, 1))))


@pytest.mark.parametrize("name", ["huber", "cauchy", "dcs"])
def test_kernel_costs_and_weights(name):
    kernel = RobustKernel(name, 2.0)
    s = np.array([0.0, 1.0, 3.9, 4.0, 100.0, 1e6])
    cost, weight = kernel.cost_and_weight(s)
    assert np.all(np.diff(cost) >= 0) and np.all(cost <= s + 1e-12)
    assert np.all((weight > 0) & (weight <= 1)) and weight[-1] < 0.05
    h = 1e-6  # the weight is rho'(s): check against a numerical derivative
    plus, minus = kernel.cost_and_weight(s[1:] + h)[0], kernel.cost_and_weight(s[1:] - h)[0]
    assert np.allclose(weight[1:], (plus - minus) / (2 * h), rtol=1e-5)
    with pytest.raises(ValueError):
        RobustKernel(name, -1.0)
    with pytest.raises(ValueError):
        RobustKernel("tukey")


def test_kernels_reduce_to_least_squares_on_clean_small_errors():
    sim = simulate(SimulationConfig(num_poses=120, seed=2))
    plain = optimize(sim.graph)
    wide = RobustKernels(loop_closure=RobustKernel("huber", 1e3))
    robust = optimize(sim.graph, SolverConfig(kernels=wide))
    assert np.allclose(robust.poses, plain.poses, atol=1e-8)
    assert robust.chi2_final == pytest.approx(plain.chi2_final, rel=1e-9)


def test_kernel_limits_damage_from_one_wrong_closure_with_a_good_start():
    sim = simulate(SimulationConfig(num_poses=200, seed=3))
    graph, _ = add_wrong_closures(sim.graph, 0.02, seed=1)
    clean = ate(optimize(sim.graph).poses, sim.ground_truth)
    start = graph.copy()
    start.set_poses(optimize(sim.graph).poses)
    plain = ate(optimize(start, SolverConfig(initialization="none")).poses, sim.ground_truth)
    kernels = RobustKernels(loop_closure=RobustKernel("dcs", 1.0))
    robust = ate(optimize(start, SolverConfig(initialization="none", kernels=kernels)).poses,
                 sim.ground_truth)
    assert robust < plain and robust < 1.5 * clean


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
@pytest.mark.parametrize("fraction", [0.1, 0.25])
def test_robust_pipeline_survives_wrong_closures(scenario, fraction):
    sim = simulate(SimulationConfig(scenario=scenario, num_poses=600, seed=4))
    graph, wrong = add_wrong_closures(sim.graph, fraction, seed=5)
    clean = ate(optimize(sim.graph).poses, sim.ground_truth)
    corrupted = ate(optimize(graph).poses, sim.ground_truth)
    result = optimize_robust(graph)
    assert result.final.success
    assert not result.inliers[wrong].any()  # every wrong closure dropped
    good = (graph.edge_kind == EdgeKind.LOOP_CLOSURE) & ~wrong
    assert result.inliers[good].mean() > 0.98
    assert ate(result.poses, sim.ground_truth) < 1.1 * clean < corrupted


def test_robust_pipeline_on_a_clean_graph_equals_least_squares():
    sim = simulate(SimulationConfig(num_poses=300, seed=6))
    result = optimize_robust(sim.graph)
    assert result.inliers.all()
    assert np.allclose(result.poses, optimize(sim.graph).poses, atol=1e-6)
    with pytest.raises(ValueError):
        RobustPipelineConfig(dcs_schedule=())
