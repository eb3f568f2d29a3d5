"""The back-end's timer on the incremental optimizer against the batch one.

A simulated 2D or 3D stream (odometry with drift, true and wrong loop closures) goes into two
back-ends that differ only in ``optimizer``; both tick every 25 keyframes with the
consistency gate on.  After the refinement (``optimize_now``), the incremental one holds
batch Gauss-Newton's estimate (1e-6) and rejected the same closures; a gate removal and a
stale result make it rebuild its smoother from the graph, never run on a wrong one.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.backend import Backend, run_optimization
from graph_slam_backend.backend.optimization.covariance_scale import CovarianceScale
from graph_slam_backend.backend.optimization.smoother_link import SmootherLink
from graph_slam_backend.eval.simulation import SimulationConfig, add_wrong_closures, simulate
from graph_slam_backend.geometry import group, pose_to_pose7
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.solver.kernel_dispatch import load_compiled
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2

# Without the compiled loops the tree's kernels run as plain Python: right, but minutes for
# these streams.
pytestmark = pytest.mark.skipif(load_compiled()[0] is None, reason="the compiled loops were not "
                                "built with the package: the tree's plain-Python kernels are "
                                "too slow for these streams")

COV = {2: np.diag([2.5e-3, 2.5e-3, 1e6, 1e6, 1e6, 1e-4]).tolist(),
       3: np.diag([2.5e-3, 2.5e-3, 2.5e-3, 1e-4, 1e-4, 1e-4]).tolist()}
STEP_NS = 100_000_000


def _stream(wrong: float, dim: int = 2) -> tuple[np.ndarray, list[tuple[int, int, np.ndarray]]]:
    scenario = "manhattan" if dim == 2 else "helix"
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=400, seed=5)).graph
    if wrong:
        graph, _ = add_wrong_closures(graph, wrong, seed=2)
    odometry = np.flatnonzero(graph.edge_kind == EdgeKind.ODOMETRY)
    steps = graph.measurements[odometry[np.argsort(graph.edge_j[odometry])]]
    g = group(dim)
    poses = [graph.poses[0]]
    for z in steps:
        poses.append(g.compose(poses[-1][None], z[None])[0])
    closures = [(int(i), int(j), graph.measurements[k]) for k, (i, j) in
                enumerate(zip(graph.edge_i, graph.edge_j, strict=True))
                if graph.edge_kind[k] == EdgeKind.LOOP_CLOSURE]
    return np.array(poses), closures


def _run(optimizer: str, wrong: float, every: int = 25, ticks: list | None = None,
         dim: int = 2, **overrides) -> Backend:
    backend = Backend(BackendConfig(mode=f"{dim}d", keyframe_distance=0.0, keyframe_angle=0.0,
                                    optimizer=optimizer, max_linear_speed=float("inf"),
                                    max_angular_speed=float("inf"),
                                    max_step_mahalanobis=float("inf"), **overrides))
    poses, closures = _stream(wrong, dim)
    by_newer: dict[int, list] = {}
    for i, j, z in closures:
        by_newer.setdefault(max(i, j), []).append((i, j, z))
    for k, pose in enumerate(poses):
        backend.add_odometry(1_000_000_000 + k * STEP_NS, pose_to_pose7(pose, dim), COV[dim])
        for i, j, z in by_newer.get(k, []):
            backend.add_loop_closure(1_000_000_000 + i * STEP_NS, 1_000_000_000 + j * STEP_NS,
                                     pose_to_pose7(z, dim), COV[dim])
        if k and k % every == 0:
            snapshot = backend.prepare_optimization(full=False)
            summary = backend.apply_optimization(snapshot, run_optimization(snapshot))
            if ticks is not None:
                ticks.append(summary)
    backend.optimize_now()
    return backend


def _wrong_pairs(wrong: float, dim: int) -> set[tuple[int, int]]:
    scenario = "manhattan" if dim == 2 else "helix"
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=400, seed=5)).graph
    if not wrong:
        return set()
    graph, bad = add_wrong_closures(graph, wrong, seed=2)
    return set(zip(graph.edge_i[bad].tolist(), graph.edge_j[bad].tolist(), strict=True))


def _pairs(backend: Backend) -> set[tuple[int, int]]:
    g = backend.graph
    return set(zip(g.edge_i.tolist(), g.edge_j.tolist(), strict=True))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("wrong", [0.0, 0.2])
def test_incremental_timer_ends_at_the_batch_estimate(wrong: float, dim: int) -> None:
    """Least squares (one optimum; a robust kernel's flat valley has many points within its
    tolerance, the smoother's tests check it as a batch fixed point), gate on.

    Both gates remove every wrong closure and keep every true one (the wrong closures whose
    older stamp is the newer are refused on arrival).  The refined estimate is batch
    Gauss-Newton's on the graph it kept, started from the batch back-end's estimate.
    """
    batch = _run("batch", wrong, dim=dim, loop_closure_kernel="none")
    incremental = _run("incremental", wrong, dim=dim, loop_closure_kernel="none")
    bad = _wrong_pairs(wrong, dim)
    assert not bad & _pairs(batch) and not bad & _pairs(incremental)
    assert _pairs(batch) == _pairs(incremental)
    for b in (batch, incremental):
        assert (b.counters["closures_rejected_inconsistent"]
                + b.counters.get("closures_rejected_stamp_order", 0)) == len(bad)
    graph = incremental.graph.copy()
    if _pairs(batch) == _pairs(incremental):
        graph.set_poses(batch.keyframe_poses())
    reference = optimize(graph, SolverConfig(initialization="none"))
    ours = chi2(incremental.graph)
    assert abs(ours - reference.chi2_final) <= 1e-6 * reference.chi2_final
    np.testing.assert_allclose(incremental.keyframe_poses(), reference.poses, atol=1e-6)
    if _pairs(batch) == _pairs(incremental):
        np.testing.assert_allclose(incremental.keyframe_poses(), batch.keyframe_poses(),
                                   atol=1e-6)


def test_a_removed_closure_outside_the_smoother_rebuilds_it() -> None:
    backend = _run("incremental", 0.0)
    link = backend._optimization._smoother
    rebuilds = link.rebuilds
    closure = int(np.flatnonzero(backend.graph.edge_kind == EdgeKind.LOOP_CLOSURE)[0])
    backend._optimization.remove_edges(np.array([closure]))
    summary = backend.optimize_now()
    assert summary.accepted and link.rebuilds == rebuilds + 1
    assert link.smoother.num_edges == backend.graph.num_edges


@pytest.mark.parametrize("dim", [2, 3])
def test_the_prefix_check_without_comparing_agrees_with_the_comparison(
        dim: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Wrong closures make the gate remove edges (in the smoother and then in the graph):
    at every job, when the O(1) check says the smoother's edges are the graph's first, the
    comparison of every edge says so too; it decides alone on the ticks after which nothing
    was removed."""
    calls = {"fast": 0, "compared": 0}
    holds = SmootherLink._holds_prefix

    def checked(link: SmootherLink, graph, fixed) -> bool:  # noqa: ANN001
        answer = holds(link, graph, fixed)
        sm = link.smoother
        if sm is not None and link._only_appended(graph):
            calls["fast"] += 1
            assert answer == (not sm.failed and link._same_prefix(graph, fixed))
        else:
            calls["compared"] += 1
        return answer

    monkeypatch.setattr(SmootherLink, "_holds_prefix", checked)
    backend = _run("incremental", 0.2, dim=dim, loop_closure_kernel="none")
    assert backend.counters["closures_rejected_inconsistent"] > 0
    assert calls["fast"] > 0 and calls["compared"] > 0


@pytest.mark.parametrize("dim", [2, 3])
def test_the_covariance_scale_measures_the_chi2_the_graph_scores(
        dim: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The total taken from the smoother's kept squared errors is ``chi2(graph)`` bit for
    bit; it is taken on the ticks that removed nothing, the whole evaluation on the others."""
    taken = {"kept": 0, "whole": 0}
    update = CovarianceScale.update

    def checked(scale: CovarianceScale, graph, held=None) -> None:  # noqa: ANN001
        total = None if held is None else held()
        taken["whole" if total is None else "kept"] += 1
        assert total is None or total == chi2(graph)
        update(scale, graph, held)

    monkeypatch.setattr(CovarianceScale, "update", checked)
    _run("incremental", 0.2, dim=dim, loop_closure_kernel="none")
    assert taken["kept"] > 0 and taken["whole"] > 0


def test_a_snapshot_shares_the_edges_and_keeps_what_it_saw() -> None:
    """The snapshot copies no edge row; the live graph's removals and growth after it leave
    its edges as they were."""
    backend = _run("incremental", 0.0)
    live = backend.graph
    snapshot = backend.prepare_optimization(full=False)
    seen = snapshot.graph.copy()
    assert np.shares_memory(snapshot.graph.information, live.information)
    assert not np.shares_memory(snapshot.graph.poses, live.poses)
    backend._optimization.remove_edges(
        np.flatnonzero(live.edge_kind == EdgeKind.LOOP_CLOSURE)[:5])
    live = backend._keyframes.flush()
    live.add_edges(live.edge_i[:3], live.edge_j[:3], live.measurements[:3],
                   live.information[:3], EdgeKind.LOOP_CLOSURE)
    for name in ("edge_i", "edge_j", "measurements", "information", "edge_kind", "poses"):
        np.testing.assert_array_equal(getattr(snapshot.graph, name), getattr(seen, name))


def test_corrected_pose_takes_the_root_marginal_of_the_tree() -> None:
    batch = _run("batch", 0.0)
    incremental = _run("incremental", 0.0)
    store = incremental._keyframes
    assert store.marginal_hint is not None
    assert store.marginal_hint[0] == (store.estimate_version, store.closure_version)
    assert store.marginal_hint[1] == incremental.num_keyframes - 1
    ours, theirs = incremental.corrected_pose(), batch.corrected_pose()
    np.testing.assert_allclose(ours.pose, theirs.pose, atol=1e-6)
    np.testing.assert_allclose(ours.covariance, theirs.covariance, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("limit", [{"tick_max_iterations": 1},
                                   {"optimization_time_budget": 1e-9}])
def test_tick_limits_cap_the_rounds_of_an_update(limit: dict) -> None:
    free, capped = [], []
    _run("incremental", 0.0, ticks=free, loop_closure_max_error=0.0)
    _run("incremental", 0.0, ticks=capped, loop_closure_max_error=0.0, **limit)
    assert max(t.iterations for t in free) > 1  # a loop closing takes a second round
    assert all(t.accepted and t.iterations == 1 for t in capped)


def test_auto_means_incremental_with_the_compiled_kernels_only() -> None:
    from graph_slam_backend.backend.optimization.smoother_link import incremental_in_use
    from graph_slam_backend.solver.kernel_dispatch import compiled

    assert incremental_in_use("auto", 2) == (compiled() is not None)
    assert incremental_in_use("auto", 3) == (compiled() is not None)
    assert incremental_in_use("incremental", 3) and not incremental_in_use("batch", 2)
