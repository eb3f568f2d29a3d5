"""Simulated drives with position fixes, some wrong: plain least squares, the clean optimum,
and ``optimize --robust`` (``optimize_robust_factors``), ATE in the world frame.

Run from the repository root::

    nice -n 10 .venv/bin/python bench/bench_position_fixes.py [--poses 1000] [--seeds 3]

Each drive is ``eval.simulation.simulate`` (2D Manhattan walk, 3D helix; its odometry and
loop closures) with ``eval.position_fixes.add_position_fixes`` (a fix every 5 poses, 1-3 m
noise, 5 % of them 20-50 m off). "clean" is least squares with the wrong fixes' weights at
zero; every method starts from the odometry estimate. ATE: position RMSE against the truth,
no alignment. Target (issue 21): every wrong fix removed and the robust ATE at most 1.2x the
clean one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)

import numpy as np  # noqa: E402

from graph_slam_backend.eval.position_fixes import (  # noqa: E402
    FixConfig,
    add_position_fixes,
    world_ate,
)
from graph_slam_backend.eval.simulation import SimulationConfig, simulate  # noqa: E402
from graph_slam_backend.solver.optimizer import Optimizer, optimize  # noqa: E402
from graph_slam_backend.solver.robust_priors import optimize_robust_factors  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Print one markdown row per drive."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=1000)
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args(argv)
    print("| drive | seed | fixes | wrong | removed: wrong / good | ATE least squares [m] | "
          "ATE clean [m] | ATE robust [m] | robust / clean | robust time [s] |")
    print("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|")
    for scenario in ("manhattan", "helix"):
        for seed in range(args.seeds):
            sim = simulate(SimulationConfig(scenario=scenario, num_poses=args.poses,
                                            seed=seed))
            graph, wrong = add_position_fixes(sim.graph, sim.ground_truth,
                                              FixConfig(seed=seed + 10))
            truth, dim = sim.ground_truth, graph.dim
            plain = optimize(graph)
            clean = Optimizer().optimize(graph, prior_weights=(None, (~wrong).astype(float)))
            robust = optimize_robust_factors(graph)
            removed = robust.rejected["position_priors"]
            bad = np.isin(removed, np.flatnonzero(wrong))
            ate = [world_ate(r.poses, truth, dim) for r in (plain, clean, robust.final)]
            print(f"| {scenario} {dim}D | {seed} | {graph.position_priors.count} | "
                  f"{int(wrong.sum())} | {int(bad.sum())} / {int((~bad).sum())} | "
                  f"{ate[0]:.3f} | {ate[1]:.3f} | {ate[2]:.3f} | {ate[2] / ate[1]:.2f} | "
                  f"{robust.time_s:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
