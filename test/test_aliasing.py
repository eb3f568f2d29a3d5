"""Perceptual aliasing: group simulator, aliasing guard, robust pipeline on clean graphs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from graph_slam_backend.backend.closures.retrial import HeldClosures
from graph_slam_backend.eval.aliasing import AliasingConfig, add_aliasing_group
from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.io.g2o import read_g2o
from graph_slam_backend.solver.aliasing_guard import (
    RejectedClaims,
    aliased_closures,
    anchored_rejections,
    supported_closures,
)
from graph_slam_backend.solver.optimizer import optimize
from graph_slam_backend.solver.robust_pipeline import optimize_robust
from graph_slam_backend.validation.reasons import Reason

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"


@pytest.fixture(scope="module")
def sim():
    return simulate(SimulationConfig(num_poses=400, seed=1))


@pytest.mark.parametrize("mode", ["replace", "add"])
def test_group_claims_one_rigid_transform(sim, mode):
    graph, truth = sim.graph, sim.ground_truth
    cfg = AliasingConfig(shift=2.0, rotation=math.pi / 2, length=60, mode=mode,
                         translation_sigma=0.0, rotation_sigma=0.0)
    out, wrong = add_aliasing_group(graph, truth, cfg)
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    assert wrong.sum() == 60
    assert out.num_edges == graph.num_edges + (60 if mode == "add" else 0)
    assert (out.edge_kind[wrong] == EdgeKind.LOOP_CLOSURE).all()
    i, j, z = out.edge_i[wrong], out.edge_j[wrong], out.measurements[wrong]
    # noise-free: every wrong closure places pose j at the same T * X_j
    lie = group(2)
    claimed = lie.compose(truth[i], z)
    transforms = lie.compose(claimed, lie.inverse(truth[j]))
    np.testing.assert_allclose(transforms, transforms[:1].repeat(60, 0), atol=1e-9)
    assert abs(abs(transforms[0, 2]) - math.pi / 2) < 1e-9
    # consecutive closures of the run, and in "replace" the true ones of the run are gone
    assert np.all(np.diff(np.sort(j)) >= 0)
    if mode == "replace":
        assert np.count_nonzero(out.edge_kind == EdgeKind.LOOP_CLOSURE) == loops.sum()
    else:
        assert np.all(i != graph.edge_i[loops][np.searchsorted(graph.edge_j[loops], j)])


def test_group_config_is_checked():
    with pytest.raises(ValueError, match="mode"):
        AliasingConfig(mode="swap")
    with pytest.raises(ValueError, match="length"):
        AliasingConfig(length=0)


def _split(graph, edges):
    """Return a copy of the graph without ``edges``."""
    rest = graph.copy()
    rest.remove_edges(edges)
    return rest


def test_guard_repeats_a_rejected_group_and_spares_true_closures(sim):
    """A wrong closure of a rejected run is aliased; a true one of the same stretch is not."""
    graph, truth = sim.graph, sim.ground_truth
    cfg = AliasingConfig(shift=1.0, length=20, mode="add", seed=3)
    out, wrong = add_aliasing_group(graph, truth, cfg)
    out.set_poses(truth)  # a well localized estimate
    wrong_edges = np.flatnonzero(wrong)
    order = np.argsort(out.edge_j[wrong_edges])
    first, later = wrong_edges[order[:5]], wrong_edges[order[5:]]
    # the first wrong ones contradict the true closures just before them: they start a group
    # when clearly refuted, not when rejected near the threshold (or with no statistic)
    assert anchored_rejections(out, first, np.full(5, 25.0), 10, 10.0).all()
    assert anchored_rejections(out, first, np.full(5, np.nan), 10, 10.0).all()
    assert not anchored_rejections(out, first, np.full(5, 19.0), 10, 10.0).any()
    claims = RejectedClaims(3)
    claims.add(out, first)  # the gate rejected them: remembered, then removed
    is_later = np.isin(np.arange(out.num_edges), later)
    out, wrong = _split(out, first), np.delete(wrong, first)
    later = np.flatnonzero(np.delete(is_later, first))
    newer = out.edge_j[later]
    true_same_stretch = np.flatnonzero(
        (out.edge_kind == EdgeKind.LOOP_CLOSURE) & ~wrong
        & (out.edge_j >= newer.min()) & (out.edge_j <= newer.max()))
    candidates = np.concatenate([later, true_same_stretch])
    edges, distances = aliased_closures(out, candidates, claims, 10, 10.0)
    assert set(edges.tolist()) <= set(later.tolist())
    assert edges.size >= later.size // 2  # the run is carried on as it arrives
    assert (distances <= 10.0).all()
    assert aliased_closures(out, candidates, claims, 0, 10.0)[0].size == 0  # disabled
    # closures of the run not judged yet (given back to the gate, say) clear none of the
    # others: taken for accepted, their claims would
    given_back, rest_of_run = later[0:8:2], later[1:8:2]
    caught, _ = aliased_closures(out, rest_of_run, claims, 10, 10.0, unjudged=given_back)
    assert caught.size >= rest_of_run.size // 2
    cleared, _ = aliased_closures(out, rest_of_run, claims, 10, 10.0)
    assert cleared.size < caught.size


def test_a_rejection_without_nearby_accepted_closures_starts_no_group(sim):
    graph, truth = sim.graph, sim.ground_truth
    g = graph.copy()
    g.set_poses(truth)
    loops = np.flatnonzero(g.edge_kind == EdgeKind.LOOP_CLOSURE)
    loops = loops[np.argsort(g.edge_j[loops])]
    lone = loops[len(loops) // 2]
    others = np.setdiff1d(loops, lone)
    near = others[np.abs(g.edge_j[others] - g.edge_j[lone]) <= 10]
    alone = _split(g, near)
    edge = np.flatnonzero((alone.edge_i == g.edge_i[lone]) & (alone.edge_j == g.edge_j[lone]))
    assert not anchored_rejections(alone, edge, [50.0], 10, 10.0).any()
    # a true closure agrees with the accepted ones nearby, so it starts none either
    assert not anchored_rejections(g, np.array([lone]), [50.0], 10, 10.0).any()


def test_claim_record_is_bounded(sim):
    claims = RejectedClaims(3, capacity=7)
    loops = np.flatnonzero(sim.graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    claims.add(sim.graph, loops[:5])
    claims.add(sim.graph, loops[5:12])
    assert claims.older.size == claims.newer.size == claims.measurements.shape[0] == 7
    assert (claims.older < claims.newer).all()


def test_held_true_closures_are_supported_and_a_wrong_group_is_not(sim):
    """Held closures come back when an accepted closure of their window claims their place."""
    graph, truth = sim.graph, sim.ground_truth
    cfg = AliasingConfig(shift=2.0, length=20, mode="add", seed=3)
    out, wrong = add_aliasing_group(graph, truth, cfg)
    out.set_poses(truth)
    loops = np.flatnonzero((out.edge_kind == EdgeKind.LOOP_CLOSURE) & ~wrong)
    true_held = loops[len(loops) // 2:len(loops) // 2 + 4]
    wrong_held = np.flatnonzero(wrong)[:6]
    held = HeldClosures(3, 3, capacity=8)
    edges = np.concatenate([true_held, wrong_held])
    held.add(out, edges, np.stack([edges, edges + 1], 1), np.zeros(edges.size))
    assert held.size == 8  # bounded: the oldest two are gone
    rest = _split(out, np.concatenate([true_held, np.flatnonzero(wrong)]))
    none = np.zeros(0, np.int64)
    supported = supported_closures(rest, held, 10, 10.0, none)
    assert supported[:2].all() and not supported[2:].any()
    assert not supported_closures(rest, held, 0, 10.0, none).any()  # the guard off
    # closures not judged yet are no evidence: with every closure of the graph unjudged,
    # nothing is supported
    unjudged = np.flatnonzero(rest.edge_kind == EdgeKind.LOOP_CLOSURE)
    assert not supported_closures(rest, held, 10, 10.0, unjudged).any()
    taken = held.take(supported)
    assert held.size == 6 and taken[0].size == 2
    np.testing.assert_array_equal(taken[4], np.stack([true_held[2:], true_held[2:] + 1], 1))


def test_held_closures_rejoin_the_graph_and_the_counts(sim):
    """A closure held as aliased is judged again once accepted ones support its place."""
    from graph_slam_backend.backend import Backend
    from graph_slam_backend.geometry import pose_to_pose7
    from graph_slam_backend.params.config import BackendConfig

    graph = sim.graph
    b = Backend(BackendConfig(mode="2d", keyframe_distance=0.0, keyframe_angle=0.0,
                              keyframe_time=0.0, max_linear_speed=math.inf,
                              max_angular_speed=math.inf, max_step_mahalanobis=math.inf))
    t0, dt = 1_000_000_000, 100_000_000
    cov = np.diag([2.5e-3, 2.5e-3, 1e6, 1e6, 1e6, 1e-4]).tolist()
    loops = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    by_newer = {int(graph.edge_j[e]): e for e in loops}
    for k in range(graph.num_poses):
        b.add_odometry(t0 + k * dt, pose_to_pose7(graph.poses[k], 2), cov)
        if k in by_newer:
            e = by_newer[k]
            b.add_loop_closure(t0 + int(graph.edge_i[e]) * dt, t0 + k * dt,
                               pose_to_pose7(graph.measurements[e], 2), cov)
    assert b.optimize_now().accepted
    kept = len(b.loop_closure_stamps())
    cycle = b._optimization
    store_graph = b.graph
    closures = np.flatnonzero(store_graph.edge_kind == EdgeKind.LOOP_CLOSURE)[10:13]
    stamps = [cycle._closures.edge_stamps[int(e)] for e in closures]
    cycle._held.add(store_graph, closures, np.asarray(stamps), np.zeros(3))  # as the guard does
    cycle._gate_out(closures, np.zeros(3), 10.0, accounted=False, reason=Reason.ALIASED)
    assert len(b.loop_closure_stamps()) == kept - 3
    assert b.counters["closures_rejected_aliased"] == 3
    assert b.optimize_now().accepted
    assert len(b.loop_closure_stamps()) == kept
    assert b.counters["closures_rejected_aliased"] == 0
    assert b.counters["closures_readmitted"] == 3
    assert b.counters["closures_accepted"] == kept
    assert cycle._held.size == 0 and not cycle._closures.unverified


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_robust_pipeline_keeps_clean_closures(scenario):
    sim = simulate(SimulationConfig(scenario=scenario, num_poses=300, seed=2))
    plain = optimize(sim.graph)
    robust = optimize_robust(sim.graph)
    loops = sim.graph.edge_kind == EdgeKind.LOOP_CLOSURE
    assert robust.inliers[loops].mean() >= 0.99
    assert robust.final.chi2_final == pytest.approx(plain.chi2_final, rel=1e-6)


def test_robust_pipeline_keeps_intel_closures():
    path = DATASETS / "intel.g2o"
    if not path.exists():
        pytest.skip(f"{path} is absent (the shared datasets are not next to the repository)")
    graph = read_g2o(path)
    plain = optimize(graph)
    robust = optimize_robust(graph)
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    assert robust.inliers[loops].mean() >= 0.99
    assert robust.final.chi2_final == pytest.approx(plain.chi2_final, rel=1e-6)
