"""Wrong loop closures: ATE of the robust settings against the clean graph's, side by side.

For each dataset with ground truth (m3500, city10000 in ../shared/datasets), random wrong loop
closures are added (graph_slam_backend.eval.simulation.add_wrong_closures: random pose pairs, random
measurements, the information of a real closure) at each fraction, and every method optimizes
from the file's (odometry) initial estimate. ATE is the position RMSE after SE(2) alignment
against ``*_groundtruth.g2o``. Prints a markdown table; numbers are not asserted anywhere.

Besides the simulated scenarios of the tests, two synthetic ones are run too (``manhattan``,
``helix``: graph_slam_backend.eval.simulation, 2000 poses, ground truth known).

``--streamed``: the synthetic scenarios are also streamed through the back-end as a bag replay
would (bench/streaming.py: closures in record order, an optimization every 2 s of bag time,
the shipped robust defaults), with the aliasing guard and without it
(``loop_closure_group_window`` 0); ATE over the keyframes against the clean stream's.

Usage: ``.venv/bin/python bench/bench_outliers.py [m3500 city10000 manhattan helix]
[--fractions 0.1 0.25] [--streamed]``
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from graph_slam_backend.eval.simulation import SimulationConfig, add_wrong_closures, simulate
from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error
from graph_slam_backend.io.g2o import read_g2o
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.robust_pipeline import optimize_robust

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
STREAMED_POSES = 1500


def methods() -> dict:
    """Return the methods compared: name -> function(graph) -> (poses, seconds)."""

    def least_squares(graph):
        result = optimize(graph)
        return result.poses, result.time_s

    def kernel(name, width):
        def run(graph):
            config = SolverConfig(kernels=RobustKernels(loop_closure=RobustKernel(name, width)))
            result = optimize(graph, config)
            return result.poses, result.time_s
        return run

    def pipeline(graph):
        result = optimize_robust(graph)
        return result.poses, result.time_s

    return {"least squares": least_squares, "Cauchy (c=1)": kernel("cauchy", 1.0),
            "DCS (phi=1)": kernel("dcs", 1.0), "DCS (phi=10)": kernel("dcs", 10.0),
            "optimize --robust": pipeline}


def load(name: str):
    """Return ``(graph, ground truth poses)`` of a dataset or a simulated scenario."""
    if name in ("manhattan", "helix"):
        sim = simulate(SimulationConfig(scenario=name, num_poses=2000, seed=1))
        return sim.graph, sim.ground_truth
    return read_g2o(DATASETS / f"{name}.g2o"), read_g2o(DATASETS / f"{name}_groundtruth.g2o").poses


def main() -> None:
    """Run the comparison and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="*", default=["m3500", "city10000", "manhattan",
                                                        "helix"])
    parser.add_argument("--fractions", nargs="*", type=float, default=[0.1, 0.25])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--streamed", action="store_true",
                        help="also stream the synthetic scenarios through the back-end")
    args = parser.parse_args()
    print("| dataset | wrong closures | method | ATE [m] | ATE / clean | time [s] |")
    print("|---|---:|---|---:|---:|---:|")
    for name in args.datasets:
        graph, truth = load(name)
        clean = absolute_trajectory_error(optimize(graph).poses, truth).translation.rmse
        print(f"| {name} | 0 | least squares (clean) | {clean:.3f} | 1.00 | |")
        for fraction in args.fractions:
            corrupted, wrong = add_wrong_closures(graph, fraction, args.seed)
            for label, run in methods().items():
                start = time.perf_counter()
                poses, _ = run(corrupted)
                seconds = time.perf_counter() - start
                ate = absolute_trajectory_error(poses, truth).translation.rmse
                print(f"| {name} | {int(wrong.sum())} ({fraction:.0%}) | {label} | {ate:.3f} | "
                      f"{ate / clean:.2f} | {seconds:.2f} |", flush=True)
    if args.streamed:
        streamed(args)


def streamed(args: argparse.Namespace) -> None:
    """Stream the synthetic scenarios with random wrong closures; print a second table."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from streaming import stream_graph

    logging.disable(logging.WARNING)  # every rejection logs a warning
    print("\n| scenario (streamed) | wrong closures | aliasing guard | ATE [m] | ATE / clean | "
          "wrong rejected | true rejected | time [s] |")
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for name in [n for n in args.datasets if n in ("manhattan", "helix")]:
        sim = simulate(SimulationConfig(scenario=name, num_poses=STREAMED_POSES, seed=1))
        clean = stream_graph(sim.graph, sim.ground_truth).ate
        print(f"| {name} | 0 | on | {clean:.3f} | 1.00 | | | |")
        for fraction in args.fractions:
            corrupted, wrong = add_wrong_closures(sim.graph, fraction, args.seed)
            for guard, window in (("on", {}), ("off", {"loop_closure_group_window": 0})):
                out = stream_graph(corrupted, sim.ground_truth, wrong, **window)
                print(f"| {name} | {int(wrong.sum())} ({fraction:.0%}) | {guard} | {out.ate:.3f} | "
                      f"{out.ate / clean:.2f} | {out.wrong_rejected}/{out.wrong_total} | "
                      f"{out.true_rejected}/{out.true_total} | {out.seconds:.1f} |", flush=True)


if __name__ == "__main__":
    main()
