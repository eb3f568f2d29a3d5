"""Perceptual aliasing: ATE of the streamed back-end with a group of agreeing wrong closures.

A simulated manhattan graph (graph_slam_backend.eval.simulation, 1500 poses, seed 1) gets
one aliasing group (graph_slam_backend.eval.aliasing: a stretch of closures all claiming a
place shifted and/or turned, "replace" or "add") and is streamed through the back-end as a
bag replay would (bench/streaming.py: 10 Hz odometry, a keyframe every 0.5 s, closures in
record order, an optimization every 2 s of bag time, the shipped robust defaults), once with
the aliasing guard (``loop_closure_group_window``, default) and once without it (0).

The reference ("clean") is the same stream with only correct closures: for "add" the
original graph, for "replace" the graph without the group's closures (the true closures of
that stretch are gone, so rejecting every wrong one is the best possible outcome; the
original graph's ATE is printed too).  Random wrong closures (add_wrong_closures, 25 % and
50 %) are streamed as well, to show the guard costs nothing there.  Prints a markdown table;
numbers are not asserted anywhere.

Usage: ``.venv/bin/python bench/bench_aliasing.py [--poses 1500] [--lengths 60 400]``
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from streaming import stream_graph  # noqa: E402

from graph_slam_backend.eval.aliasing import AliasingConfig, add_aliasing_group  # noqa: E402
from graph_slam_backend.eval.simulation import (  # noqa: E402
    SimulationConfig,
    add_wrong_closures,
    simulate,
)

#: (shift [m], rotation [rad]) of the groups.
GROUPS = ((1.0, 0.0), (3.0, 0.0), (0.0, math.pi / 2), (2.0, math.pi / 2))


def _row(case: str, reference: float, graph, truth, wrong) -> None:
    """Stream with and without the guard and print one table row."""
    cells = []
    for window in (None, 0):
        overrides = {} if window is None else {"loop_closure_group_window": window}
        out = stream_graph(graph, truth, wrong, **overrides)
        cells.append(f"{out.ate:.3f} | {out.ate / reference:.2f} | "
                     f"{out.wrong_rejected}/{out.wrong_total} | "
                     f"{out.true_rejected}/{out.true_total}")
    print(f"| {case} | {reference:.3f} | {cells[0]} | {cells[1]} |", flush=True)


def main() -> None:
    """Run the cases and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=1500)
    parser.add_argument("--lengths", nargs="*", type=int, default=[60, 400])
    parser.add_argument("--fractions", nargs="*", type=float, default=[0.25, 0.5])
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # every rejection logs a warning
    sim = simulate(SimulationConfig(num_poses=args.poses, seed=args.seed))
    graph, truth = sim.graph, sim.ground_truth
    clean = stream_graph(graph, truth).ate
    print(f"manhattan, {args.poses} poses, "
          f"{int((graph.edge_kind == 1).sum())} closures; clean stream ATE {clean:.3f} m\n")
    print("| case | clean ATE [m] | guard: ATE [m] | / clean | wrong rejected | "
          "true rejected | no guard: ATE [m] | / clean | wrong rejected | true rejected |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for mode in ("replace", "add"):
        for shift, rotation in GROUPS:
            for length in args.lengths:
                cfg = AliasingConfig(shift=shift, rotation=rotation, length=length, mode=mode)
                aliased, wrong = add_aliasing_group(graph, truth, cfg)
                reference = clean
                if mode == "replace":
                    oracle = aliased.copy()
                    oracle.remove_edges(np.flatnonzero(wrong))
                    reference = stream_graph(oracle, truth).ate
                case = (f"{mode}, {shift:g} m, {math.degrees(rotation):.0f} deg, "
                        f"{int(wrong.sum())} closures")
                _row(case, reference, aliased, truth, wrong)
    for fraction in args.fractions:
        corrupted, wrong = add_wrong_closures(graph, fraction, args.seed)
        _row(f"random wrong closures {fraction:.0%} ({int(wrong.sum())})", clean, corrupted,
             truth, wrong)


if __name__ == "__main__":
    main()
