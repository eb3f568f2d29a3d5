"""Perceptual aliasing: group simulator, aliasing guard, robust pipeline on clean graphs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from graph_slam_backend.backend.aliasing_guard import (
    RejectedClaims,
    aliased_closures,
    anchored_rejections,
)
from graph_slam_backend.eval.aliasing import AliasingConfig, add_aliasing_group
from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.io.g2o import read_g2o
from graph_slam_backend.solver.optimizer import optimize
from graph_slam_backend.solver.robust_pipeline import optimize_robust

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
    assert anchored_rejections(out, first, 10, 10.0).all()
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
    assert not anchored_rejections(alone, edge, 10, 10.0).any()
    # a true closure agrees with the accepted ones nearby, so it starts none either
    assert not anchored_rejections(g, np.array([lone]), 10, 10.0).any()


def test_claim_record_is_bounded(sim):
    claims = RejectedClaims(3, capacity=7)
    loops = np.flatnonzero(sim.graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    claims.add(sim.graph, loops[:5])
    claims.add(sim.graph, loops[5:12])
    assert claims.older.size == claims.newer.size == claims.measurements.shape[0] == 7
    assert (claims.older < claims.newer).all()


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
