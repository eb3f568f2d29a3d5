"""The incremental smoother and its Bayes tree against batch Gauss-Newton and direct solves.

* Partial re-elimination is exact: after every update with the whole back-substitution
  (``wildfire_threshold`` 0), ``delta`` is the solution of the whole linear system at the
  linearization points (a dense solve), and the newest pose's root marginal is the inverse
  of that system's block.  With the partial one (the default) it is within a few
  thresholds of that solution and solves fewer cliques; its compiled loop and its
  reference agree.
* After :meth:`refine`, the estimate is batch Gauss-Newton's optimum (chi2 to 1e-6 relative,
  poses to 1e-6) on 2D and 3D streams, with fixed poses and with a robust kernel.
* The plain-Python tree kernels (the numpy path) and the compiled ones give the same
  results.
* Chunks of dead cliques are released: the tree's memory follows the live tree.
"""

from __future__ import annotations

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver import kernel_dispatch
from graph_slam_backend.solver.incremental import (
    CLIMB_TOLERANCE,
    IncrementalSmoother,
    SmootherConfig,
    largest_components,
)
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2, linearize

BUILT = kernel_dispatch.load_compiled()[0] is not None


def _graph(dim: int, num_poses: int = 160, seed: int = 3) -> PoseGraph:
    scenario = "manhattan" if dim == 2 else "helix"
    return simulate(SimulationConfig(scenario=scenario, num_poses=num_poses, seed=seed)).graph


def _stream(graph: PoseGraph, smoother: IncrementalSmoother, every: int = 25,
            fixed: np.ndarray | None = None, check=None) -> None:  # noqa: ANN001
    """Feed ``graph`` pose by pose (dead-reckoned from the smoother), an update per chunk."""
    g = group(graph.dim)
    fixed = np.zeros(graph.num_poses, bool) if fixed is None else fixed
    fixed = fixed.copy()
    if not fixed.any():
        fixed[0] = True
    newer = np.maximum(graph.edge_i, graph.edge_j)
    smoother.add_poses(graph.poses[:1], fixed[:1])
    for start in range(1, graph.num_poses, every):
        stop = min(start + every, graph.num_poses)
        last = smoother.estimate()[-1]
        guesses = []
        for v in range(start, stop):  # a fixed pose is where the graph has it
            k = np.flatnonzero((graph.edge_i == v - 1) & (graph.edge_j == v))[0]
            last = graph.poses[v] if fixed[v] else g.compose(last[None],
                                                             graph.measurements[k][None])[0]
            guesses.append(last)
        smoother.add_poses(np.array(guesses), fixed[start:stop])
        sel = np.flatnonzero((newer >= start) & (newer < stop))
        smoother.add_edges(graph.edge_i[sel], graph.edge_j[sel], graph.measurements[sel],
                           graph.information[sel], graph.edge_kind[sel])
        smoother.update()
        if check is not None:
            check(smoother, stop)


def _prefix(graph: PoseGraph, n: int) -> PoseGraph:
    keep = np.flatnonzero(np.maximum(graph.edge_i, graph.edge_j) < n)
    out = PoseGraph(graph.dim)
    out.add_poses(graph.poses[:n])
    out.add_edges(graph.edge_i[keep], graph.edge_j[keep], graph.measurements[keep],
                  graph.information[keep], graph.edge_kind[keep])
    return out


def _dense_system(sm: IncrementalSmoother) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``H``, ``b`` over the free poses at ``theta``, and the free poses."""
    g = PoseGraph(sm.dim)
    g.add_poses(sm.theta)
    g.add_edges(sm.graph.edge_i, sm.graph.edge_j, sm.graph.measurements, sm.graph.information,
                sm.graph.edge_kind)
    e, a, b = linearize(g, sm.theta)
    d = sm.d
    n = sm.num_poses
    h = np.zeros((n * d, n * d))
    grad = np.zeros(n * d)
    w = sm.graph.information * sm.weights[:, None, None]
    for k in range(sm.num_edges):  # the reference: one edge at a time
        i, j = sm.graph.edge_i[k], sm.graph.edge_j[k]
        jac = np.zeros((d, n * d))
        jac[:, i * d:(i + 1) * d] = a[k]
        jac[:, j * d:(j + 1) * d] += b[k]
        h += jac.T @ w[k] @ jac
        grad += jac.T @ w[k] @ e[k]
    free = np.flatnonzero(~sm.fixed)
    idx = (free[:, None] * d + np.arange(d)).reshape(-1)
    return h[np.ix_(idx, idx)], grad[idx], free


@pytest.mark.parametrize("dim", [2, 3])
def test_every_update_solves_the_whole_linear_system(dim: int) -> None:
    graph = _graph(dim, 120)
    seen = []

    def check(sm: IncrementalSmoother, n: int) -> None:
        h, grad, free = _dense_system(sm)
        exact = np.linalg.solve(h, -grad).reshape(-1, sm.d)
        np.testing.assert_allclose(sm.delta[free], exact, rtol=1e-7, atol=1e-9)
        marginal = sm.last_marginal()
        assert marginal is not None  # the newest pose is last in the root clique
        inverse = np.linalg.inv(h)[-sm.d:, -sm.d:]
        np.testing.assert_allclose(marginal, inverse, rtol=1e-6, atol=1e-12)
        seen.append(n)

    _stream(graph, IncrementalSmoother(dim, SmootherConfig(wildfire_threshold=0.0)), every=20,
            check=check)
    assert seen[-1] == graph.num_poses and len(seen) >= 5


@pytest.mark.parametrize("dim", [2, 3])
def test_refined_estimate_is_the_batch_optimum(dim: int) -> None:
    graph = _graph(dim, 300)
    sm = IncrementalSmoother(dim)
    _stream(graph, sm)
    report = sm.refine()
    batch = optimize(graph, SolverConfig(initialization="none"))
    ours = chi2(graph, sm.estimate())
    assert abs(ours - batch.chi2_final) <= 1e-6 * batch.chi2_final
    assert abs(report.chi2 - ours) <= 1e-9 * ours
    np.testing.assert_allclose(sm.estimate(), batch.poses, atol=1e-6)


def test_fixed_poses_stay_and_the_rest_is_the_batch_optimum() -> None:
    graph = _graph(2, 200)
    fixed = np.zeros(graph.num_poses, bool)
    fixed[[0, 57, 130]] = True
    reference = graph.copy()
    reference.fixed[:] = fixed
    sm = IncrementalSmoother(2)
    _stream(graph, sm, fixed=fixed)
    sm.refine()
    batch = optimize(reference, SolverConfig(initialization="none"))
    np.testing.assert_allclose(sm.estimate(), batch.poses, atol=1e-6)
    np.testing.assert_array_equal(sm.delta[fixed], 0.0)


def test_a_robust_kernel_reaches_a_batch_robust_optimum() -> None:
    """Robust costs have several minima: the refined estimate is one batch IRLS keeps."""
    graph = _graph(2, 250)
    kernels = RobustKernels(loop_closure=RobustKernel("cauchy", 1.0))
    sm = IncrementalSmoother(2, SmootherConfig(kernels=kernels, weight_threshold=0.0))
    _stream(graph, sm)
    report = sm.refine(relative_tolerance=1e-12)
    start = graph.copy()
    start.set_poses(sm.estimate())
    batch = optimize(start, SolverConfig(initialization="none", kernels=kernels,
                                         relative_tolerance=1e-12))
    assert abs(report.chi2 - batch.chi2_final) <= 1e-6 * batch.chi2_final
    np.testing.assert_allclose(sm.estimate(), batch.poses, atol=1e-3)  # a flat valley


@pytest.mark.skipif(not BUILT, reason="the compiled loops were not built with the package: "
                    "no compiled path to compare")
@pytest.mark.parametrize("dim", [2, 3])
def test_numpy_path_gives_the_compiled_results(dim: int) -> None:
    graph = _graph(dim, 100)
    results = {}
    for mode in ("numpy", "compiled"):
        with kernel_dispatch.using_kernels(mode):
            sm = IncrementalSmoother(dim)
            _stream(graph, sm, every=20)
            middle = sm.estimate()
            sm.refine()
            results[mode] = (middle, sm.estimate())
    np.testing.assert_allclose(results["numpy"][0], results["compiled"][0], atol=1e-9)
    np.testing.assert_allclose(results["numpy"][1], results["compiled"][1], atol=1e-9)


def test_removing_an_edge_re_eliminates_its_poses_exactly() -> None:
    graph = _graph(2, 150)
    sm = IncrementalSmoother(2, SmootherConfig(wildfire_threshold=0.0))
    _stream(graph, sm)
    closure = int(np.flatnonzero(np.abs(graph.edge_i - graph.edge_j) > 1)[3])
    sm.remove_edges([closure])
    sm.update()
    h, grad, free = _dense_system(sm)
    np.testing.assert_allclose(sm.delta[free], np.linalg.solve(h, -grad).reshape(-1, 3),
                               rtol=1e-7, atol=1e-9)


def test_memory_follows_the_live_tree() -> None:
    graph = _graph(2, 600)
    sm = IncrementalSmoother(2)
    _stream(graph, sm, every=10)
    tree = sm.tree
    held = sum(a.size + b.size for a, b in zip(tree.l_chunks, tree.u_chunks, strict=True))
    live = int(np.asarray(tree.chunk_live).sum())
    assert live > 0 and held <= 2 * live + 1000
    assert tree.num_slots <= 4 * int(tree.alive.sum()) + 1024


def test_a_re_eliminated_top_is_freed_before_its_successor_is_factored() -> None:
    """The peak of an update holds the kept subtrees and one top, not the old top too."""
    graph = _graph(2, 600)
    sm = IncrementalSmoother(2)
    _stream(graph, sm, every=10)
    tree = sm.tree
    factor = tree.kernels["factor_cliques"]
    held_then = []

    def spy(*args):  # noqa: ANN002, ANN202
        held_then.append(sum(a.size + b.size for a, b in zip(tree.l_chunks, tree.u_chunks,
                                                              strict=True)))
        return factor(*args)

    tree.kernels = {**tree.kernels, "factor_cliques": spy}
    free = ~sm.fixed
    before = int(np.asarray(tree.chunk_live).sum())
    tree.eliminate(np.flatnonzero(free), free, sm._factors_in, sm._constrained_order())
    assert before > 0 and held_then == [0]  # every clique re-eliminated: nothing old held
    sm.tree.solve(sm.delta)
    h, grad, keep = _dense_system(sm)
    np.testing.assert_allclose(sm.delta[keep], np.linalg.solve(h, -grad).reshape(-1, 3),
                               rtol=1e-7, atol=1e-9)


def test_compaction_keeps_every_link_in_the_live_tree() -> None:
    """Dropping dead slots renumbers parents, children and siblings: every link of a live
    slot points to a live slot (or is -1), a root has no sibling, through compactions (a
    new top's root kept a stale sibling link from its slot's former clique, and the first
    compaction after it failed with an IndexError in the recall bench)."""
    graph = _graph(2, 1500)
    sm = IncrementalSmoother(2)
    sm.tree.compact_slack = 16  # compact often (no full re-elimination clears the tree here)
    compactions, slots = [0], [0]

    def check(sm: IncrementalSmoother, n: int) -> None:
        tree = sm.tree
        compactions[0] += tree.num_slots < slots[0]
        slots[0] = tree.num_slots
        live = np.flatnonzero(tree.alive[:tree.num_slots])
        alive = np.zeros(tree.num_slots + 1, bool)
        alive[live] = True
        for name in ("parent", "first_child", "next_sibling"):
            links = getattr(tree, name)[live]
            assert ((links == -1) | ((links >= 0) & alive[np.minimum(links, tree.num_slots)])
                    ).all(), name
        roots = live[tree.parent[live] < 0]
        assert (tree.next_sibling[roots] == -1).all()

    _stream(graph, sm, every=3, check=check)
    assert compactions[0] >= 1
    sm.refine()
    np.testing.assert_allclose(chi2(graph, sm.estimate()), optimize(graph).chi2_final,
                               rtol=1e-6)


def test_an_update_that_climbs_relinearizes_until_it_does_not() -> None:
    """Stale linearization points can raise chi2 near the optimum; the update takes it back.

    On this stream (manhattan, seed 3, an update per 20 poses) the update ending at 61
    poses rose from 22.3466 to 22.3523 before the climb rounds existed.
    """
    graph = simulate(SimulationConfig(scenario="manhattan", num_poses=400, seed=3)).graph
    reports = []
    sm = IncrementalSmoother(2)
    original = sm.update

    def recorded(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        reports.append(original(*args, **kwargs))
        return reports[-1]

    sm.update = recorded
    _stream(graph, sm, every=20)
    assert any(r.climbs for r in reports)
    for r in reports:
        start = r.chi2_history[0]
        assert r.chi2 <= start + CLIMB_TOLERANCE * abs(start) + 1e-12, r.chi2_history


@pytest.mark.skipif(not BUILT, reason="the compiled loops were not built with the package: "
                    "the plain-Python tree kernels are too slow here")
@pytest.mark.parametrize("dim", [2, 3])
def test_disabled_closures_leave_the_objective_and_come_back(dim: int) -> None:
    """Closures disabled in place: the refined estimate is the optimum without them; put
    back, the optimum with them; the smoother keeps every edge in its place."""
    graph = _graph(dim)
    sm = IncrementalSmoother(dim)
    _stream(graph, sm)
    loops = np.flatnonzero(sm.graph.edge_kind == 1)[::3]
    order = sm.graph.edge_j.copy()
    sm.set_enabled(loops, False)
    sm.refine()
    without = sm.graph.copy()
    without.remove_edges(loops)
    without.set_poses(sm.estimate())
    reference = optimize(without, SolverConfig(initialization="none"))
    assert abs(sm.cost() - reference.chi2_final) <= 1e-6 * reference.chi2_final
    np.testing.assert_array_equal(sm.graph.edge_j, order)
    sm.set_enabled(loops, True)
    sm.refine()
    full = sm.graph.copy()
    full.set_poses(sm.estimate())
    back = optimize(full, SolverConfig(initialization="none"))
    assert abs(sm.cost() - back.chi2_final) <= 1e-6 * back.chi2_final
    assert back.chi2_final > reference.chi2_final


@pytest.mark.parametrize("dim", [2, 3])
def test_the_partial_solve_stays_near_the_whole_one_and_solves_less(dim: int) -> None:
    """iSAM2's partial update (``wildfire_threshold``): after every update ``delta`` is within
    a few thresholds of the whole system's solution, the children lists are the parent
    pointers', and fewer cliques are solved than the whole tree holds (on these small
    graphs 70-97 % at 1e-3; the savings are the scale drives')."""
    graph = _graph(dim, 240)
    threshold = 1e-3
    worst, solved, held = [], [], []
    sm = IncrementalSmoother(dim, SmootherConfig(wildfire_threshold=threshold))
    original = sm.update

    def recorded(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        report = original(*args, **kwargs)
        solved.append(report.solved_cliques)
        held.append(report.rounds * int(sm.tree.alive.sum()))
        return report

    def check(sm: IncrementalSmoother, n: int) -> None:
        h, grad, free = _dense_system(sm)
        exact = np.linalg.solve(h, -grad).reshape(-1, sm.d)
        worst.append(float(np.abs(sm.delta[free] - exact).max()))
        tree = sm.tree
        live = np.flatnonzero(tree.alive[:tree.num_slots])
        for slot in live.tolist():
            kids, child = [], int(tree.first_child[slot])
            while child >= 0:
                kids.append(child)
                child = int(tree.next_sibling[child])
            assert sorted(kids) == sorted(live[tree.parent[live] == slot].tolist())

    sm.update = recorded
    _stream(graph, sm, every=10, check=check)
    assert max(worst) <= 10 * threshold, worst
    assert sum(solved) < sum(held), (sum(solved), sum(held))
    sm.refine()
    h, grad, free = _dense_system(sm)  # the refinement solves the whole tree
    np.testing.assert_allclose(sm.delta[free], np.linalg.solve(h, -grad).reshape(-1, sm.d),
                               rtol=1e-7, atol=1e-9)


@pytest.mark.skipif(not BUILT, reason="the compiled loops were not built with the package: "
                    "no compiled path to compare")
@pytest.mark.parametrize("dim", [2, 3])
def test_the_partial_solve_is_the_same_in_both_kernels(dim: int) -> None:
    """Every partial solve of a stream, run by the compiled loop and by the reference on the
    same tree and the same ``delta``: the same cliques solved, the same ``delta`` and
    ``changed`` to rounding."""
    from graph_slam_backend.solver import tree_solve

    graph = _graph(dim, 160)
    calls = []
    with kernel_dispatch.using_kernels("compiled"):
        sm = IncrementalSmoother(dim, SmootherConfig(wildfire_threshold=1e-3))
        compiled = sm.tree.kernels["wildfire_substitute"]
        assert compiled is not tree_solve.wildfire_substitute

        def both(*args):  # noqa: ANN002, ANN202
            delta, changed = args[-3], args[-2]
            ref_delta, ref_changed = delta.copy(), changed.copy()
            ref = tree_solve.wildfire_substitute(*args[:-3], ref_delta, ref_changed, args[-1])
            out = compiled(*args)
            calls.append(out)
            assert out == ref
            np.testing.assert_allclose(delta, ref_delta, rtol=1e-12, atol=1e-14)
            np.testing.assert_array_equal(changed, ref_changed)
            return out

        sm.tree.kernels["wildfire_substitute"] = both
        _stream(graph, sm, every=16)
    assert len(calls) >= 5 and min(calls) >= 1


@pytest.mark.parametrize("dim", [2, 3])
def test_squared_errors_at_estimate_are_those_of_the_whole_estimate(dim: int) -> None:
    """Retracting only the edges' poses gives the numbers of ``estimate()``, bit for bit."""
    graph = _graph(dim, num_poses=80)
    sm = IncrementalSmoother(dim)
    _stream(graph, sm)
    sm.delta[:] = np.random.default_rng(5).normal(0.0, 0.02, sm.delta.shape)
    sm.delta[sm.fixed] = 0.0
    for edges in (np.zeros(0, np.int64), np.arange(sm.num_edges)[::3], np.array([4, 4, 0])):
        np.testing.assert_array_equal(sm.squared_errors_at_estimate(edges),
                                      sm.squared_errors(sm.estimate(), edges))


def test_largest_components_are_the_reduction_s() -> None:
    """The column-at-a-time maximum is numpy's ``max(axis=1, initial=0)``, NaN and -0 too."""
    delta = np.random.default_rng(2).normal(0.0, 0.1, (50, 6))
    delta[3, 2], delta[4] = np.nan, -0.0
    for d in (delta, delta[:, :3], delta[:0]):
        np.testing.assert_array_equal(largest_components(d),
                                      np.abs(d).max(axis=1, initial=0.0))
