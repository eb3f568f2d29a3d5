"""Position fixes (GPS) with wrong ones among them: ``optimize --robust`` on factor graphs.

A simulated drive (2D Manhattan walk, 3D helix) with a fix every 5 poses, 1-3 m noise, 5 %
of them 20-50 m off: the robust pipeline removes every wrong fix, and its ATE in the world
frame (no alignment) is at most 1.2x that of the optimum of the graph without the wrong
fixes. Plain least squares is bent by them (checked, so that the test can fail).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from graph_slam_backend.eval.position_fixes import FixConfig, add_position_fixes, world_ate
from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.io.g2o_factors import read_factor_graph, write_factor_graph
from graph_slam_backend.optimize import main
from graph_slam_backend.solver.optimizer import Optimizer, optimize
from graph_slam_backend.solver.robust_priors import optimize_robust_factors


def _drive(scenario: str, seed: int):  # noqa: ANN202
    sim = simulate(SimulationConfig(scenario=scenario, num_poses=600, seed=seed))
    graph, wrong = add_position_fixes(sim.graph, sim.ground_truth, FixConfig(seed=seed + 10))
    return graph, wrong, sim.ground_truth


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_every_wrong_fix_removed_and_the_ate_kept(scenario: str) -> None:
    graph, wrong, truth = _drive(scenario, seed=1)
    dim = graph.dim
    assert wrong.sum() >= 3
    robust = optimize_robust_factors(graph)
    rejected = robust.rejected["position_priors"]
    assert set(np.flatnonzero(wrong)) <= set(rejected.tolist())
    clean = Optimizer().optimize(graph, prior_weights=(None, (~wrong).astype(float)))
    plain = optimize(graph)
    ate_clean = world_ate(clean.poses, truth, dim)
    assert world_ate(robust.final.poses, truth, dim) <= 1.2 * ate_clean
    assert world_ate(plain.poses, truth, dim) > 1.5 * ate_clean  # the wrong fixes do bend it


def test_cli_robust_drops_the_wrong_fixes(tmp_path, capsys) -> None:  # noqa: ANN001
    graph, wrong, _ = _drive("manhattan", seed=2)
    src, out = tmp_path / "fixes.g2o", tmp_path / "out.g2o"
    write_factor_graph(graph, src)
    assert main([str(src), "--robust", "--json", "-o", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["rejected_position_priors"] >= int(wrong.sum())
    kept = read_factor_graph(out)
    assert kept.position_priors.count == graph.position_priors.count - \
        summary["rejected_position_priors"]
