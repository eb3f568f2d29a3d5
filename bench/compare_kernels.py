"""numpy kernels against the compiled loops: same optimum, and the time of each.

Run from the repository root (``make venv`` builds the compiled loops with the package)::

    .venv/bin/python bench/compare_kernels.py              # the 14 reference datasets
    .venv/bin/python bench/compare_kernels.py m3500 garage --repeat 5

For every file: default ``optimize`` (``SolverConfig()``) with each implementation of the
per-edge kernels (:mod:`graph_slam_backend.solver.kernel_dispatch`), best of ``--repeat``,
and the differences: final chi2 (relative), poses (max abs), iterations. As a scale for the
pose difference, "conditioning" is the pose difference of two numpy runs whose measurements
differ by 1e-15 relative (rounding-sized): on an ill-conditioned problem (garage, ais2klinik)
the optimum itself moves by that much under rounding, whichever kernels compute it.

``--cli``: the command line instead, each run a process of its own (``python -m
graph_slam_backend.optimize FILE --json`` with ``GRAPH_SLAM_BACKEND_KERNELS=numpy`` and
``auto``, interleaved, best of ``--repeat``): its ``time_s`` and the whole process's wall
time, against the target ``time_s(auto) <= 1.05 time_s(numpy) + 20 ms``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO_ROOT = BENCH_DIR.parent
sys.path[:0] = [str(p) for p in (BENCH_DIR, REPO_ROOT) if str(p) not in sys.path]

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)

import numpy as np  # noqa: E402
from check_optima import BEST_KNOWN  # noqa: E402

from graph_slam_backend.io.g2o import read_g2o  # noqa: E402
from graph_slam_backend.solver.kernel_dispatch import using_kernels  # noqa: E402
from graph_slam_backend.solver.optimizer import SolverConfig, optimize  # noqa: E402

DATASETS = REPO_ROOT.parent / "shared" / "datasets"


def _best(graph, repeat: int):  # noqa: ANN001, ANN202 - a PoseGraph; (result, seconds)
    best, result = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        result = optimize(graph, SolverConfig())
        best = min(best, time.perf_counter() - start)
    return result, best


def compare(name: str, repeat: int) -> str:
    """Return one markdown row for dataset ``name``."""
    graph = read_g2o(str(DATASETS / f"{name}.g2o"))
    with using_kernels("numpy"):
        ref, t_ref = _best(graph, repeat)
        nudged = graph.copy()
        rng = np.random.default_rng(0)
        z = nudged.measurements
        z[:] = z * (1.0 + 1e-15 * rng.standard_normal(z.shape))
        conditioning = float(np.max(np.abs(optimize(nudged, SolverConfig()).poses - ref.poses)))
    with using_kernels("compiled") as active:
        if active != "compiled":
            raise SystemExit("the compiled loops were not built: nothing to compare")
        fast, t_fast = _best(graph, repeat)
    rel = abs(fast.chi2_final - ref.chi2_final) / max(abs(ref.chi2_final), 1e-300)
    poses = float(np.max(np.abs(fast.poses - ref.poses)))
    return (f"| {name} | {ref.chi2_final:.10g} | {rel:.1e} | {poses:.1e} | {conditioning:.1e} "
            f"| {ref.iterations} / {fast.iterations} | {t_ref * 1e3:.1f} | {t_fast * 1e3:.1f} "
            f"| {t_ref / t_fast:.2f} |")


def _cli_run(name: str, mode: str) -> tuple[float, float, int]:
    """Run the CLI once on ``name`` with ``mode``; return its time_s, process wall, iterations."""
    import json
    import os
    import subprocess

    env = dict(os.environ, GRAPH_SLAM_BACKEND_KERNELS=mode)
    command = [sys.executable, "-m", "graph_slam_backend.optimize",
               str(DATASETS / f"{name}.g2o"), "--json"]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
    wall = time.perf_counter() - start
    report = json.loads(done.stdout)
    return float(report["time_s"]), wall, int(report["iterations"])


def compare_cli(name: str, repeat: int) -> str:
    """Return one markdown row: the CLI's time_s and wall time with numpy and with auto."""
    runs: dict[str, list[tuple[float, float, int]]] = {"numpy": [], "auto": []}
    for _ in range(repeat):
        for mode in runs:
            runs[mode].append(_cli_run(name, mode))
    t_np, t_auto = (min(r[0] for r in runs[m]) for m in ("numpy", "auto"))
    w_np, w_auto = (min(r[1] for r in runs[m]) for m in ("numpy", "auto"))
    limit = 1.05 * t_np + 0.020
    return (f"| {name} | {runs['numpy'][0][2]} / {runs['auto'][0][2]} | {t_np * 1e3:.1f} "
            f"| {t_auto * 1e3:.1f} | {t_auto / t_np:.2f} | {limit * 1e3:.1f} "
            f"| {'met' if t_auto <= limit else 'NOT met'} | {w_np:.3f} | {w_auto:.3f} |")


def main(argv: list[str] | None = None) -> int:
    """Compare the named datasets (default: the 14 reference files) and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=list(BEST_KNOWN))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--cli", action="store_true",
                        help="time the command line's time_s and process wall time instead")
    args = parser.parse_args(argv)
    if args.cli:
        print("| dataset | iterations numpy / auto | time_s numpy [ms] | time_s auto [ms] "
              "| auto / numpy | limit 1.05 numpy + 20 ms | target | process wall numpy [s] "
              "| process wall auto [s] |")
        print("|---|---:|---:|---:|---:|---:|---|---:|---:|")
        for name in args.names:
            print(compare_cli(name, args.repeat), flush=True)
        return 0
    print("| dataset | chi2 (numpy) | chi2 rel. diff | poses max diff | conditioning "
          "| iterations numpy / compiled | numpy [ms] | compiled [ms] | speed-up |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.names:
        print(compare(name, args.repeat), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
