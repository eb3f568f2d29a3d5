"""Loop-closure recall on long-loop streams: true closures kept, wrong kept, ATE over the optimum.

Not a test; CI never runs it (``test/test_loop_closure_recall.py`` is its short version).

Streams (simulated, ground truth, every node a keyframe, 10 Hz odometry, closures recorded
0.5 s after their newer stamp, an optimization every 2 s of bag time, the shipped defaults
otherwise: ``optimizer: auto``, DCS 10, gate 10, innovation test, aliasing guard):

* ``make_bag``'s ``manhattan`` (2D grid walk, 1 m a node at 1 s a node) and ``helix`` (3D
  storeys, 0.79 m a node);
* :mod:`graph_slam_backend.eval.long_loops`: ``corridor`` (2D 60 x 10 m loop, laps both
  ways, 1.5 m/s), ``outdoor`` (2D 330 m wavy loop, 2 m/s), ``garage`` (3D car park, four
  floors up and down, 1.5 m/s), a node every 0.5 s.

Each stream clean and with 25 % random wrong closures
(:func:`graph_slam_backend.eval.simulation.add_wrong_closures` with ``avoid_linked``: none
on a pose pair that a true closure links), through :func:`streaming.stream_graph` with
``optimizer`` ``auto`` (incremental with the compiled kernels) and ``batch``; ``--node`` also
plays one stream
to the live node (``python -m graph_slam_backend.node``, ``use_sim_time``, ``play --clock``)
and reads its saved graph.

Columns: true closures kept / total, wrong kept / total, ATE RMSE of the result, the ATE of
the batch optimum of the graph with every true closure and no wrong one
(``solver.optimize``, chordal start), their ratio, the optimizations' wall time p50 / p95 /
max (from snapshot to applied result, as ``~/stats``), the stream's wall time.

Usage: ``.venv/bin/python bench/bench_recall.py [--quick] [--kinds K ...] [--seeds 1 2]
[--durations 600] [--optimizers auto batch] [--fractions 0 0.25] [--node]
[--set NAME=VALUE ...] [--json FILE]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)  # before numpy loads: the solver's BLAS calls are small

import numpy as np  # noqa: E402
from streaming import stream_graph  # noqa: E402

from graph_slam_backend.bags.simulated.make_bag import simulate_source  # noqa: E402
from graph_slam_backend.eval.long_loops import (  # noqa: E402
    LONG_LOOP_KINDS,
    LongLoopConfig,
    simulate_long_loops,
)
from graph_slam_backend.eval.simulation import add_wrong_closures  # noqa: E402
from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error  # noqa: E402
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph  # noqa: E402
from graph_slam_backend.params.config import BackendConfig  # noqa: E402
from graph_slam_backend.solver.optimizer import SolverConfig, optimize  # noqa: E402

KINDS = ("manhattan", "helix", "corridor", "outdoor", "garage")
#: Node period (s) of each kind: make_bag's default for its simulations, 0.5 s for the rest.
NODE_PERIOD = {"manhattan": 1.0, "helix": 1.0, **{k: 0.5 for k in LONG_LOOP_KINDS}}
#: The shipped iteration cap (stream_graph's replay parameters raise it to 100).
SHIPPED = {"max_iterations": next(f.default for f in dataclasses.fields(BackendConfig)
                                  if f.name == "max_iterations")}


def make_stream(kind: str, duration: float, seed: int) -> tuple[PoseGraph, np.ndarray, float]:
    """The graph, ground truth and node period of one simulated stream."""
    period = NODE_PERIOD[kind]
    if kind in LONG_LOOP_KINDS:
        sim = simulate_long_loops(LongLoopConfig(kind=kind, duration_s=duration,
                                                 node_period_s=period, seed=seed))
        return sim.graph, sim.ground_truth, period
    graph, truth = simulate_source(kind, int(duration / period) + 1, seed)
    return graph, truth, period


def stated_information(graph: PoseGraph, factor: float) -> PoseGraph:
    """``graph`` with every edge's information times ``factor`` (a front-end stating its
    sigmas at ``1 / sqrt(factor)`` of the errors; the noise stays as drawn)."""
    if factor == 1.0:
        return graph
    out = PoseGraph(graph.dim)
    out.add_poses(graph.poses)
    out.add_edges(graph.edge_i, graph.edge_j, graph.measurements, graph.information * factor,
                  graph.edge_kind)
    return out


def pairs_of(graph: PoseGraph, edges: np.ndarray) -> np.ndarray:
    """``(K, 2)`` pose pairs ``(older, newer)`` of ``edges``."""
    i, j = graph.edge_i[edges], graph.edge_j[edges]
    return np.stack([np.minimum(i, j), np.maximum(i, j)], 1)


def optimum_ate(graph: PoseGraph, truth: np.ndarray) -> float:
    """ATE RMSE of the batch optimum of ``graph`` (every true closure, no wrong one)."""
    result = optimize(graph, SolverConfig())
    return float(absolute_trajectory_error(result.poses, truth).translation.rmse)


def _ms(run_ms: dict) -> str:
    cells = [run_ms.get(k) for k in ("p50_ms", "p95_ms", "max_ms")]
    return " / ".join("-" if c is None else f"{c:.0f}" for c in cells)


def run_stream(kind: str, duration: float, seed: int, fraction: float, optimizer: str,
               reference: float, graph: PoseGraph, truth: np.ndarray, period: float,
               overrides: dict | None = None) -> dict:
    """Stream one case in-process (``overrides``: back-end parameters); return its row."""
    wrong = None
    if fraction > 0:
        graph, wrong = add_wrong_closures(graph, fraction, seed + 1000, avoid_linked=True)
    out = stream_graph(graph, truth, wrong, node_period_s=period, optimizer=optimizer,
                       **{**SHIPPED, **(overrides or {})})
    return {
        "stream": f"{kind} {duration:.0f} s seed {seed}", "kind": kind, "seed": seed,
        "duration_s": duration, "wrong_fraction": fraction, "optimizer": optimizer,
        "true_kept": out.true_total - out.true_rejected, "true_total": out.true_total,
        "wrong_kept": out.wrong_total - out.wrong_rejected, "wrong_total": out.wrong_total,
        "ate": out.ate, "ate_optimum": reference, "ate_ratio": out.ate / reference,
        "run_ms": out.run_ms, "seconds": out.seconds,
        "rejected": {k: v for k, v in out.counters.items()
                     if k.startswith("closures_rejected_") and v},
    }


def run_node(kind: str, duration: float, seed: int, fraction: float, reference: float,
             graph: PoseGraph, truth: np.ndarray, period: float, rate: float) -> dict:
    """Play one stream to the live node (sim time) and score its saved graph."""
    from node_harness import BenchClient, isolate_ros, stop_node

    from graph_slam_backend.backend.persistence import read_saved
    from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, write_bag

    wrong = np.zeros(graph.num_edges, bool)
    if fraction > 0:
        graph, wrong = add_wrong_closures(graph, fraction, seed + 1000, avoid_linked=True)
    wrong_pairs = {tuple(p) for p in pairs_of(graph, np.flatnonzero(wrong)).tolist()}
    loops = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    true_pairs = {tuple(p) for p in pairs_of(graph, loops).tolist()} - wrong_pairs
    isolate_ros("gsb_bench_recall_")
    work = Path(tempfile.mkdtemp(prefix="gsb_recall_node_"))
    made = write_bag(graph, work / "bag", MakeBagConfig(node_period_s=period, seed=0), truth)
    defaults = {f.name: f.default for f in dataclasses.fields(BackendConfig)
                if f.name.startswith(("loop_closure_", "odometry_kernel", "optimizer"))}
    params = made.write_parameters(work / "params.yaml", graph_file=str(work / "map.g2o"),
                                   **{**defaults, **SHIPPED})
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(__file__).resolve().parents[1]),
                                                    env.get("PYTHONPATH", "")) if p)
    log = (work / "node.log").open("w")
    node = subprocess.Popen([sys.executable, "-m", "graph_slam_backend.node", "--ros-args",
                             "--params-file", str(params), "-p", "use_sim_time:=true"],
                            env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)
    start = time.perf_counter()
    client = BenchClient(node, "gsb_bench_recall")
    try:
        client.stats(timeout=60.0)  # the node is up
        subprocess.run([sys.executable, "-m", "graph_slam_backend.play", str(work / "bag"),
                        "--rate", str(rate), "--clock", "--quiet", "--wait-for-subscribers",
                        "30"], env=env, check=True)
        client.wait_until(lambda: client.stats()["closures_received"] >= made.closure_messages,
                          120.0, "every closure")
        client.call("optimize", timeout=300.0)
        stats = client.stats()
        client.call("save_graph", timeout=120.0)
    finally:
        client.close()
        stop_node(node, 30.0)
        log.close()
    saved, _, state = read_saved(work / "map.g2o", made.backend_config())
    kinds = np.asarray(state["edge_kinds"])
    kept = {tuple(p) for p in pairs_of(saved, np.flatnonzero(
        kinds == EdgeKind.LOOP_CLOSURE)).tolist()}
    ate = float(absolute_trajectory_error(saved.poses, truth[:saved.num_poses])
                .translation.rmse)
    return {
        "stream": f"{kind} {duration:.0f} s seed {seed}", "kind": kind, "seed": seed,
        "duration_s": duration, "wrong_fraction": fraction, "optimizer": "node (auto)",
        "true_kept": len(kept & true_pairs), "true_total": len(true_pairs),
        "wrong_kept": len(kept & wrong_pairs), "wrong_total": len(wrong_pairs),
        "ate": ate, "ate_optimum": reference, "ate_ratio": ate / reference,
        "run_ms": stats["optimization_run_ms"], "seconds": time.perf_counter() - start,
        "rejected": {k: v for k, v in stats.items()
                     if k.startswith("closures_rejected_") and v},
    }


def _print_row(row: dict) -> None:
    print(f"| {row['stream']} | {row['wrong_fraction']:.0%} | {row['optimizer']} | "
          f"{row['true_kept']}/{row['true_total']} | {row['wrong_kept']}/{row['wrong_total']} | "
          f"{row['ate']:.3f} | {row['ate_optimum']:.3f} | {row['ate_ratio']:.2f} | "
          f"{_ms(row['run_ms'])} | {row['seconds']:.1f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    """Run the grid of streams and print the recall table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--durations", nargs="+", type=float, default=[600.0, 1200.0])
    parser.add_argument("--optimizers", nargs="+", default=["auto", "batch"])
    parser.add_argument("--fractions", nargs="+", type=float, default=[0.0, 0.25])
    parser.add_argument("--quick", action="store_true",
                        help="one seed, 600 s (the grid the README quotes first)")
    parser.add_argument("--node", action="store_true",
                        help="also play the first garage stream (or the first stream) to the "
                             "live node")
    parser.add_argument("--node-rate", type=float, default=4.0,
                        help="play rate for --node (bag time over wall time)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a back-end parameter for the in-process streams (YAML value), "
                             "e.g. --set loop_closure_kernel_width=1")
    parser.add_argument("--information-scale", type=float, default=1.0, metavar="F",
                        help="every edge's information times F after the noise is drawn "
                             "(F > 1: covariances stated smaller than the errors)")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    import yaml

    overrides = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in args.set)}
    if args.quick:
        args.seeds, args.durations = args.seeds[:1], [600.0]
    logging.disable(logging.WARNING)  # the rejections' warnings: counted in the table
    print("| stream | wrong | optimizer | true kept | wrong kept | ATE [m] | optimum ATE [m] | "
          "ATE / optimum | run p50 / p95 / max [ms] | wall [s] |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for kind in args.kinds:
        for duration in args.durations:
            for seed in args.seeds:
                graph, truth, period = make_stream(kind, duration, seed)
                graph = stated_information(graph, args.information_scale)
                reference = optimum_ate(graph, truth)
                for fraction in args.fractions:
                    for optimizer in args.optimizers:
                        rows.append(run_stream(kind, duration, seed, fraction, optimizer,
                                               reference, graph, truth, period, overrides))
                        _print_row(rows[-1])
    if args.node:
        kind = "garage" if "garage" in args.kinds else args.kinds[0]
        graph, truth, period = make_stream(kind, args.durations[0], args.seeds[0])
        graph = stated_information(graph, args.information_scale)
        reference = optimum_ate(graph, truth)
        for fraction in args.fractions:
            rows.append(run_node(kind, args.durations[0], args.seeds[0], fraction, reference,
                                 graph, truth, period, args.node_rate))
            _print_row(rows[-1])
    clean = [r for r in rows if r["wrong_fraction"] == 0]
    dirty = [r for r in rows if r["wrong_fraction"] > 0]
    print()
    for name, group, recall, ratio in (("clean", clean, 0.99, 1.05),
                                       ("with wrong closures", dirty, 0.95, 1.10)):
        if group:
            low = min(r["true_kept"] / max(r["true_total"], 1) for r in group)
            worst = max(r["ate_ratio"] for r in group)
            wrong = sum(r["wrong_kept"] for r in group)
            print(f"{name}: {len(group)} runs, least recall {low:.4f} (target {recall}), "
                  f"worst ATE / optimum {worst:.3f} (target {ratio}), wrong kept {wrong}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
