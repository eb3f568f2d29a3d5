"""Landmark files: ours beside g2o GN and GTSAM GN, times as ratios, every chi2 ours.

Run from the repository root::

    nice -n 10 .venv/bin/python bench/bench_landmarks.py             # ../shared/datasets/landmarks
    .venv/bin/python bench/bench_landmarks.py FILE.g2o ... --repeat 5

For every file: our reader (``graph_slam_backend.io.g2o_factors``; GTSAM's files have no
vertex lines, so poses start from the odometry and points from their first observation),
our ``optimize`` from that estimate, and the peers of ``bench/landmark_peers.py`` from the
same estimate, all stopping at a relative chi2 decrease of ``--tolerance`` (1e-6, as
``bench_datasets.py``). Times are the optimization only, best of ``--repeat``, the runs of
ours and the peers interleaved; ``ours/peer`` is our time over the peer's (target: at most
0.7 against the faster peer). Every final estimate is scored with our chi2; ``Δ vs g2o`` is
relative to g2o GN's estimate (to GTSAM GN's on a ``.graph`` file with GTSAM's ``BR`` lines,
which g2o cannot read: e.g. GTSAM's ``examples/Data/example.graph``, read with
``frame="gtsam"`` as GTSAM reads it).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO_ROOT = BENCH_DIR.parent
for entry in (REPO_ROOT, BENCH_DIR):
    if str(entry) not in sys.path:
        sys.path.insert(0, str(entry))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)

import landmark_peers  # noqa: E402

from graph_slam_backend.io.g2o_factors import read_factor_graph  # noqa: E402
from graph_slam_backend.io.toro_landmarks import read_toro_landmarks  # noqa: E402
from graph_slam_backend.solver.factor_linearization import FactorProblem  # noqa: E402
from graph_slam_backend.solver.kernels import RobustKernels  # noqa: E402
from graph_slam_backend.solver.linearization import Objective  # noqa: E402
from graph_slam_backend.solver.optimizer import SolverConfig, optimize  # noqa: E402
from graph_slam_backend.solver.process_setup import prepare_solver_process  # noqa: E402

DEFAULT_DIR = REPO_ROOT.parent / "shared" / "datasets" / "landmarks"


def our_chi2(graph, poses, points) -> float:  # noqa: ANN001
    """Score an estimate with our chi2 on our reading of the file."""
    problem = FactorProblem.build(graph, Objective(graph.poses, RobustKernels(), None))
    return problem.start(poses, points).chi2


def run_file(path: Path, repeat: int, tolerance: float, workdir: Path) -> list[dict]:
    """Return one row per solver for a file."""
    toro = path.suffix == ".graph"
    graph = read_toro_landmarks(path, frame="gtsam") if toro else read_factor_graph(path)
    config = SolverConfig(relative_tolerance=tolerance)
    runs: dict[str, list] = {"ours": [], "gtsam-gn": []} if toro else {
        "ours": [], "g2o-gn": [], "gtsam-gn": []}
    for _ in range(repeat):
        runs["ours"].append(optimize(graph, config))
        if toro:
            runs["gtsam-gn"].append(landmark_peers.run_gtsam_load2d(graph, path, tolerance))
            continue
        runs["g2o-gn"].append(landmark_peers.run_g2o(graph, workdir, tolerance))
        runs["gtsam-gn"].append(landmark_peers.run_gtsam(graph, tolerance))
    best = {name: min(r.time_s for r in results) for name, results in runs.items()}
    reference = runs["gtsam-gn" if toro else "g2o-gn"][-1]
    g2o_chi2 = our_chi2(graph, reference.poses, reference.points)
    rows = []
    for name, results in runs.items():
        last = results[-1]
        chi2 = our_chi2(graph, last.poses, last.points)
        rows.append({"file": path.name, "solver": name, "time_s": best[name],
                     "ours_over": best["ours"] / best[name], "iterations": last.iterations,
                     "chi2": chi2, "delta": (chi2 - g2o_chi2) / max(g2o_chi2, 1e-300)
                     if g2o_chi2 > 1e-20 else chi2 - g2o_chi2})
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print a markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--tolerance", type=float, default=1e-6)
    args = parser.parse_args(argv)
    prepare_solver_process()
    files = args.files or sorted(DEFAULT_DIR.glob("*.g2o"))
    if not files:
        print(f"no files given and none in {DEFAULT_DIR}", file=sys.stderr)
        return 2
    print("| file | solver | time [ms] | ours/this | iters | chi2 (ours) | Δ vs g2o (.graph: "
          "vs GTSAM) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    with tempfile.TemporaryDirectory() as tmp:
        for path in files:
            for row in run_file(path, args.repeat, args.tolerance, Path(tmp)):
                print(f"| {row['file']} | {row['solver']} | {1e3 * row['time_s']:.3f} | "
                      f"{row['ours_over']:.2f} | {row['iterations']} | {row['chi2']:.12g} | "
                      f"{row['delta']:+.1e} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
