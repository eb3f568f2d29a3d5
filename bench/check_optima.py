"""Check that default ``optimize`` reaches the best-known chi2 on the 14 reference datasets.

Run from the repository root::

    .venv/bin/python bench/check_optima.py            # all 14, a markdown table on stdout
    .venv/bin/python bench/check_optima.py garage mit --linear-solver scipy

Each file is read with ``read_g2o`` and optimized with ``SolverConfig()`` (what the
``optimize`` command runs without options). The result is scored twice:

* **ours**: our ``residuals.chi2``, the cost the solver minimizes. Our reader normalizes the
  file's quaternions (stored to 6-7 digits, ``|q|`` up to 7e-7 away from 1) and repairs
  indefinite information matrices (cubicle).
* **g2o**: g2o's own chi2 of our estimate (g2opy loads the file, our poses are set on its
  vertices, ``compute_active_errors``), the definition the best-known values are stated in
  (``../shared/datasets/README.md``, "Reference optima"). Needs g2opy (bench/requirements.txt);
  the column is empty without it.

A file reaches the optimum when its chi2 is at most ``best * (1 + 1e-6)``; the ``reached``
column uses the g2o score when there is one (the definition of ``best``), else ours.

When a 3D file misses, the script also runs g2o GN (tolerance 1e-12) on a copy of the file
with every quaternion normalized, and compares our chi2 with that optimum ("normalized
optimum"). On garage the best-known 1.238684 comes from g2o's cost on the raw quaternions: on
the normalized copy g2o GN ends at 1.23869058, where we end too.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO_ROOT = BENCH_DIR.parent
sys.path[:0] = [str(p) for p in (BENCH_DIR, REPO_ROOT) if str(p) not in sys.path]

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)

import numpy as np  # noqa: E402

from graph_slam_backend.io.g2o import read_g2o  # noqa: E402
from graph_slam_backend.solver.optimizer import SolverConfig, optimize  # noqa: E402
from graph_slam_backend.solver.residuals import chi2  # noqa: E402

DATASETS = REPO_ROOT.parent / "shared" / "datasets"

#: Best-known chi2 per file, g2o's definition (../shared/datasets/README.md).
BEST_KNOWN = {
    "intel": 215.830235,
    "mit": 41.163269,
    "csail": 40.555129,
    "fr079": 38.844888,
    "intel_sesync": 45.004696,
    "m3500": 137.912951,
    "city10000": 511.985164,
    "ais2klinik": 172.815579,
    "sphere2500": 727.149247,
    "garage": 1.238684,
    "torus3d": 14574.746418,
    "cubicle": 2449.175293,
    "sphere_bignoise_vertex3": 743862.717548,
    "smallgrid3d": 458.153664,
}
RELATIVE_SLACK = 1e-6


def g2o_chi2(path: Path, poses: np.ndarray) -> float | None:
    """Return g2o's own chi2 of ``poses`` (rows in vertex-id order) on the file, or None."""
    try:
        import g2opy
    except ImportError:
        return None
    opt = g2opy.SparseOptimizer()
    if not opt.load(str(path)):
        return None
    vertices = opt.vertices()
    ids = sorted(vertices.keys())
    if len(ids) != poses.shape[0]:
        return None
    for row, vid in enumerate(ids):
        vertices[vid].set_estimate_data(np.asarray(poses[row], float))
    opt.initialize_optimization()
    opt.compute_active_errors()
    value = float(opt.chi2())
    opt.clear()
    return value


def normalized_copy(path: Path, directory: Path) -> Path:
    """Write ``path`` with every vertex and edge quaternion normalized; return the copy."""
    lines = []
    for line in path.read_text(encoding="ascii").splitlines():
        tokens = line.split()
        start = {"VERTEX_SE3:QUAT": 5, "EDGE_SE3:QUAT": 6}.get(tokens[0] if tokens else "")
        if start is not None:
            q = np.array(tokens[start:start + 4], float)
            tokens[start:start + 4] = [format(v, ".17g") for v in q / np.linalg.norm(q)]
        lines.append(" ".join(tokens))
    out = directory / path.name
    out.write_text("\n".join(lines) + "\n", encoding="ascii")
    return out


def normalized_optimum(path: Path) -> float | None:
    """Return g2o GN's chi2 on the normalized copy of a 3D file (None without g2opy)."""
    try:
        import peers
    except ImportError:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        return float(peers.run_g2o(normalized_copy(path, Path(tmp)), 100, 1e-12).chi2_final)


def check(name: str, linear_solver: str) -> dict[str, object]:
    """Optimize one file with the defaults and score the result."""
    path = DATASETS / f"{name}.g2o"
    graph = read_g2o(str(path))
    start = time.perf_counter()
    result = optimize(graph, SolverConfig(linear_solver=linear_solver))
    elapsed = time.perf_counter() - start
    order = np.argsort(np.asarray(graph.vertex_ids))
    ours = float(chi2(graph, result.poses))
    theirs = g2o_chi2(path, result.poses[order])
    best = BEST_KNOWN[name]
    scored = theirs if theirs is not None else ours
    normalized = None
    if scored > best * (1.0 + RELATIVE_SLACK) and graph.dim == 3:
        normalized = normalized_optimum(path)
    return {
        "normalized": normalized,
        "name": name, "best": best, "ours": ours, "g2o": theirs,
        "rel": (scored - best) / best, "reached": scored <= best * (1.0 + RELATIVE_SLACK),
        "iterations": result.iterations, "status": result.status,
        "init": result.initialization, "algorithm": result.algorithm, "time_s": elapsed,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the check and print the table; exit 1 when a file misses its optimum."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=list(BEST_KNOWN), help="file stems")
    parser.add_argument("--linear-solver", default="auto", choices=("auto", "scipy", "cholmod"))
    args = parser.parse_args(argv)
    print("| file | best-known | ours (our chi2) | ours (g2o's chi2) | rel. to best | reached "
          "| iterations | status | init, algorithm | time [s] |")
    print("|---|---:|---:|---:|---:|---|---:|---|---|---:|")
    missed = 0
    for name in args.names:
        row = check(name, args.linear_solver)
        g2o = "-" if row["g2o"] is None else f"{row['g2o']:.6f}"
        reached = "yes" if row["reached"] else "NO"
        if not row["reached"] and row["normalized"] is not None:
            limit = row["normalized"] * (1.0 + RELATIVE_SLACK)
            gap = (row["ours"] - row["normalized"]) / row["normalized"]
            reached = (f"{'yes' if row['ours'] <= limit else 'NO'} vs the normalized optimum "
                       f"{row['normalized']:.8f} ({gap:+.1e})")
            row["reached"] = row["ours"] <= limit
        missed += not row["reached"]
        print(f"| {name} | {row['best']:.6f} | {row['ours']:.6f} | {g2o} | {row['rel']:+.1e} "
              f"| {reached} | {row['iterations']} | {row['status']} "
              f"| {row['init']}, {row['algorithm']} | {row['time_s']:.3f} |", flush=True)
    print(f"\n{len(args.names) - missed} of {len(args.names)} at the best-known chi2 "
          f"(rel. {RELATIVE_SLACK:g}; 3D misses judged against the normalized file's optimum)")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
