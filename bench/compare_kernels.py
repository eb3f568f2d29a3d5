"""numpy kernels against the compiled (numba) ones: same optimum, and the time of each.

Run from the repository root (numba installed, ``make`` warms its cache)::

    .venv/bin/python bench/compare_kernels.py              # the 14 reference datasets
    .venv/bin/python bench/compare_kernels.py m3500 garage --repeat 5

For every file: default ``optimize`` (``SolverConfig()``) with each implementation of the
per-edge kernels (:mod:`graph_slam_backend.solver.kernel_dispatch`), best of ``--repeat``,
and the differences: final chi2 (relative), poses (max abs), iterations. As a scale for the
pose difference, "conditioning" is the pose difference of two numpy runs whose measurements
differ by 1e-15 relative (rounding-sized): on an ill-conditioned problem (garage, ais2klinik)
the optimum itself moves by that much under rounding, whichever kernels compute it.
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
    with using_kernels("numba") as active:
        if active != "numba":
            raise SystemExit("numba is not importable: nothing to compare")
        fast, t_fast = _best(graph, repeat)
    rel = abs(fast.chi2_final - ref.chi2_final) / max(abs(ref.chi2_final), 1e-300)
    poses = float(np.max(np.abs(fast.poses - ref.poses)))
    return (f"| {name} | {ref.chi2_final:.10g} | {rel:.1e} | {poses:.1e} | {conditioning:.1e} "
            f"| {ref.iterations} / {fast.iterations} | {t_ref * 1e3:.1f} | {t_fast * 1e3:.1f} "
            f"| {t_ref / t_fast:.2f} |")


def main(argv: list[str] | None = None) -> int:
    """Compare the named datasets (default: the 14 reference files) and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=list(BEST_KNOWN))
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    print("| dataset | chi2 (numpy) | chi2 rel. diff | poses max diff | conditioning "
          "| iterations numpy / numba | numpy [ms] | numba [ms] | speed-up |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.names:
        print(compare(name, args.repeat), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
