"""Loop closures kept on long-loop streams: the short version of ``bench/bench_recall.py``.

A simulated drive with long loops (drift builds up between closures: the first closure of a
lap is tens of its own standard deviations off) is written as a bag by ``make_bag``'s
writer and replayed with the shipped defaults (DCS 10, gate 10, innovation test, aliasing
guard), by both optimizers, clean and with 25 % random wrong closures.  Scored against the
ground truth and against the batch optimum of the graph with every true closure.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from graph_slam_backend.bags.replay.replay import replay
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, write_bag
from graph_slam_backend.eval.long_loops import LongLoopConfig, simulate_long_loops
from graph_slam_backend.eval.simulation import add_wrong_closures
from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.solver.kernel_dispatch import load_compiled
from graph_slam_backend.solver.optimizer import SolverConfig, optimize

SHIPPED = {f.name: f.default for f in dataclasses.fields(BackendConfig)
           if f.name.startswith(("loop_closure_", "odometry_kernel", "max_iterations"))}


def _pairs(graph: PoseGraph, edges: np.ndarray) -> set[tuple[int, int]]:
    i, j = graph.edge_i[edges], graph.edge_j[edges]
    return set(zip(np.minimum(i, j).tolist(), np.maximum(i, j).tolist(), strict=True))


@pytest.fixture(scope="module", params=[("garage", 1), ("outdoor", 2)],
                ids=lambda p: f"{p[0]}-seed{p[1]}")
def stream(request):
    kind, seed = request.param
    sim = simulate_long_loops(LongLoopConfig(kind=kind, duration_s=600.0, seed=seed))
    optimum = optimize(sim.graph, SolverConfig())
    ate = absolute_trajectory_error(optimum.poses, sim.ground_truth).translation.rmse
    return sim, float(ate)


@pytest.mark.parametrize("wrong_fraction", [0.0, 0.25])
@pytest.mark.parametrize("optimizer", [
    "batch", pytest.param("incremental", marks=pytest.mark.skipif(
        load_compiled()[0] is None, reason="the compiled loops were not built with the "
        "package: the tree's plain-Python kernels are too slow for these streams"))])
def test_long_loops_keep_their_closures(stream, optimizer, wrong_fraction, tmp_path):
    sim, optimum_ate = stream
    graph, wrong = sim.graph, np.zeros(sim.graph.num_edges, bool)
    if wrong_fraction:
        graph, wrong = add_wrong_closures(graph, wrong_fraction, seed=7, avoid_linked=True)
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    true_pairs, wrong_pairs = _pairs(graph, loops & ~wrong), _pairs(graph, wrong)
    made = write_bag(graph, tmp_path / "bag", MakeBagConfig(node_period_s=0.5), sim.ground_truth)
    logging.disable(logging.WARNING)  # one warning per rejected closure
    try:
        result = replay(made.path, made.backend_config(optimizer=optimizer, **SHIPPED))
    finally:
        logging.disable(logging.NOTSET)
    kept_graph = result.backend.graph
    kept = _pairs(kept_graph, np.flatnonzero(kept_graph.edge_kind == EdgeKind.LOOP_CLOSURE))
    assert result.optimized.shape[0] == sim.ground_truth.shape[0]  # every node a keyframe
    ate = absolute_trajectory_error(result.optimized, sim.ground_truth).translation.rmse
    recall = len(kept & true_pairs) / len(true_pairs)
    assert not kept & wrong_pairs
    if wrong_fraction:
        assert recall >= 0.95 and ate <= 1.10 * optimum_ate
    else:
        assert recall >= 0.99 and ate <= 1.05 * optimum_ate
