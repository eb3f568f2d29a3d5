"""Closures sent in the inverse direction are found, counted and warned about once.

A simulated manhattan drive is written as a bag by ``make_bag``'s writer (every node a
keyframe, so a closure message carries its edge's measurement) with every closure pose
inverted, as a detector that gives the older pose in the newer frame would send it; the
replay with the shipped defaults must count the rejected ones that fit inverted and warn
once naming the convention.  The same stream sent correctly, and with 25 % random wrong
closures added, must never trigger it.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from graph_slam_backend.backend.closures.direction import COUNTER
from graph_slam_backend.bags.replay.replay import replay
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, write_bag
from graph_slam_backend.eval.simulation import SimulationConfig, add_wrong_closures, simulate
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.params.config import BackendConfig

SHIPPED = {f.name: f.default for f in dataclasses.fields(BackendConfig)
           if f.name.startswith("loop_closure_")}


@pytest.fixture(scope="module")
def sim():
    return simulate(SimulationConfig(num_poses=400, seed=4))


def _replay(graph, truth, path, caplog):
    made = write_bag(graph, path, MakeBagConfig(node_period_s=0.5), truth)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="graph_slam_backend"):
        result = replay(made.path, made.backend_config(**SHIPPED))
    warnings = [r.getMessage() for r in caplog.records if "inverted fits" in r.getMessage()]
    return result.backend.counters, warnings


def test_inverted_closures_are_counted_and_warned_once(sim, tmp_path, caplog):
    graph = sim.graph.copy()
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    graph.measurements[loops] = group(2).inverse(graph.measurements[loops])
    counters, warnings = _replay(graph, sim.ground_truth, tmp_path / "inverted", caplog)
    rejected = counters["closures_rejected_inconsistent"]
    assert rejected > 10
    # judged at the estimate, the inversions the drift hides go uncounted (about four in
    # five here, where the map has few closures to follow); the others are found
    assert counters[COUNTER] >= 10
    assert len(warnings) == 1
    assert "header.stamp (newer)" in warnings[0] and "Loop closures: direction" in warnings[0]


@pytest.mark.parametrize("wrong_fraction", [0.0, 0.25])
def test_a_correct_stream_never_triggers_it(sim, tmp_path, caplog, wrong_fraction):
    graph = sim.graph
    if wrong_fraction:
        graph, wrong = add_wrong_closures(graph, wrong_fraction, seed=3)
        assert wrong.any()
    counters, warnings = _replay(graph, sim.ground_truth, tmp_path / "correct", caplog)
    if wrong_fraction:
        assert counters["closures_rejected_inconsistent"] > 10  # the check did run
    assert counters.get(COUNTER, 0) == 0 and not warnings
    assert not np.isnan(counters["closures_accepted"])
