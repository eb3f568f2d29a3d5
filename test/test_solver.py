"""The optimizer: optimum, fixed poses, gauge, algorithms, stopping rules, failures."""

import numpy as np
import pytest
import scipy.optimize

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2, edge_errors


def reference_optimum(graph):
    """Minimize chi2 with scipy.optimize.least_squares (independent of our linear algebra)."""
    sqrt_info = np.linalg.cholesky(graph.information)  # Omega = L L^T
    n = graph.num_poses

    def unpack(v):
        if graph.dim == 2:
            return np.vstack([graph.poses[:1], v.reshape(n - 1, 3)])
        rest = v.reshape(n - 1, 6)
        q = se3.from_rotation_vector(rest[:, 3:])
        return np.vstack([graph.poses[:1], np.concatenate([rest[:, :3], q], 1)])

    def residual(v):
        e = edge_errors(graph, unpack(v))
        return np.einsum("mji,mj->mi", sqrt_info, e).reshape(-1)

    x = graph.poses[1:]
    v0 = x.reshape(-1) if graph.dim == 2 else np.concatenate(
        [x[:, :3], se3.to_rotation_vector(x[:, 3:])], 1).reshape(-1)
    sol = scipy.optimize.least_squares(residual, v0, method="trf", xtol=1e-15, ftol=1e-15,
                                       gtol=1e-15)
    return 2.0 * sol.cost


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_reaches_the_least_squares_optimum(scenario):
    sim = simulate(SimulationConfig(scenario=scenario, num_poses=60, seed=3))
    result = optimize(sim.graph)
    assert result.success
    assert result.chi2_final <= reference_optimum(sim.graph) * (1 + 1e-9)
    assert result.chi2_final == pytest.approx(chi2(sim.graph, result.poses))
    assert np.allclose(result.poses[0], sim.graph.poses[0])  # gauge: first pose held


@pytest.mark.parametrize("algorithm", ["gn", "lm", "auto"])
@pytest.mark.parametrize("initialization", ["none", "chordal"])
def test_every_algorithm_converges_to_the_same_optimum(algorithm, initialization):
    graph = simulate(SimulationConfig(num_poses=120, seed=4)).graph
    ref = optimize(graph, SolverConfig(algorithm="gn", initialization="none"))
    result = optimize(graph, SolverConfig(algorithm=algorithm, initialization=initialization,
                                          max_iterations=200))
    assert result.status == "converged"
    assert result.chi2_final == pytest.approx(ref.chi2_final, rel=1e-7)
    assert result.chi2_history[-1] == result.chi2_final
    assert result.chi2_history[0] <= result.chi2_initial


def test_graph_is_not_modified_and_fixed_subset_holds():
    sim = simulate(SimulationConfig(num_poses=80, seed=6))
    graph = sim.graph
    fixed = np.array([0, 7, 30, 31, 79])
    graph.set_fixed(fixed)
    before = graph.poses.copy()
    result = optimize(graph)
    assert np.array_equal(graph.poses, before)
    assert np.array_equal(result.poses[fixed], before[fixed])
    assert not np.allclose(result.poses[1:7], before[1:7])
    free = optimize(graph.copy(), SolverConfig())
    assert free.chi2_final == pytest.approx(result.chi2_final)


def test_fixed_pose_other_than_first_is_the_gauge():
    graph = simulate(SimulationConfig(num_poses=50, seed=7)).graph
    graph.set_fixed([25])
    result = optimize(graph)
    assert np.array_equal(result.poses[25], graph.poses[25])
    assert not np.array_equal(result.poses[0], graph.poses[0])


def test_chordal_initialization_rescues_a_bad_guess_3d():
    sim = simulate(SimulationConfig(scenario="helix", num_poses=200, seed=8, rotation_sigma=0.05))
    graph = sim.graph
    rng = np.random.default_rng(0)
    scrambled = graph.poses.copy()
    scrambled[1:, 3:] = se3.normalize_quat(rng.normal(size=(graph.num_poses - 1, 4)))
    graph.set_poses(scrambled)
    result = optimize(graph)
    assert result.initialization == "chordal" and result.success
    good = optimize(sim.graph.copy(), SolverConfig(initialization="none"))
    sim_graph_truth = sim.graph.copy()
    sim_graph_truth.set_poses(sim.ground_truth)
    ref = optimize(sim_graph_truth, SolverConfig(initialization="none"))
    assert result.chi2_final == pytest.approx(ref.chi2_final, rel=1e-6)
    assert good.success


def test_max_iterations_and_callback_stop():
    graph = simulate(SimulationConfig(num_poses=100, seed=9)).graph
    result = optimize(graph, SolverConfig(max_iterations=1, initialization="none"))
    assert result.status == "max_iterations" and result.iterations == 1
    seen = []

    def callback(iteration, value, poses):
        seen.append((iteration, value, poses.shape))
        return True

    stopped = optimize(graph, SolverConfig(callback=callback, initialization="none"))
    assert stopped.status == "stopped" and len(seen) == 1 and seen[0][2] == graph.poses.shape


def test_disconnected_graph_fails_cleanly_with_gn_and_keeps_the_estimate():
    graph = PoseGraph(2)
    graph.add_poses(np.array([[0, 0, 0], [1, 0, 0], [5, 5, 0], [6, 5, 0]], float))
    graph.add_edge(0, 1, [1.0, 0.1, 0.0], np.eye(3))
    graph.add_edge(2, 3, [1.0, 0.0, 0.0], np.eye(3))  # no link to the gauge
    result = optimize(graph, SolverConfig(algorithm="gn", initialization="none"))
    assert result.status == "failed"
    assert np.all(np.isfinite(result.poses))
    assert result.chi2_final == pytest.approx(result.chi2_initial)
    damped = optimize(graph, SolverConfig(algorithm="auto", initialization="none"))
    assert np.all(np.isfinite(damped.poses)) and damped.chi2_final < result.chi2_initial


def test_empty_and_single_pose_graphs():
    graph = PoseGraph(3)
    assert optimize(graph).status == "converged"
    graph.add_pose(se3.identity())
    assert optimize(graph).status == "converged"


def test_invalid_config_is_refused():
    with pytest.raises(ValueError, match="algorithm"):
        SolverConfig(algorithm="newton")
    with pytest.raises(ValueError, match="initialization"):
        SolverConfig(initialization="random")
    with pytest.raises(ValueError, match="max_iterations"):
        SolverConfig(max_iterations=-1)


def test_wrapped_angles_across_pi():
    graph = PoseGraph(2)
    graph.add_poses(np.array([[0, 0, np.pi - 0.01], [-1, 0, -np.pi + 0.02]]))
    graph.add_edge(0, 1, [1.0, 0.0, 0.0], np.eye(3) * 10)
    result = optimize(graph, SolverConfig(initialization="none"))
    assert result.success and result.chi2_final < 1e-20
    assert np.allclose(se2.between(result.poses[0], result.poses[1]), [1, 0, 0], atol=1e-9)


def test_negative_chi2_from_indefinite_information_is_refused():
    graph = PoseGraph(2)
    graph.add_poses(np.array([[0, 0, 0], [1, 0.5, 0]], float))
    indefinite = np.array([[1.0, 5.0, 0.0], [5.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    graph.add_edges([0], [1], [[1.0, 0.0, 0.0]], indefinite[None], check_definite=False)
    result = optimize(graph, SolverConfig(initialization="none"))
    assert result.status == "failed" and "negative" in result.message
    assert np.array_equal(result.poses, graph.poses)
