"""Where the time of one batch ``optimize`` goes, per stage, on the reference datasets.

Run from the repository root::

    .venv/bin/python bench/profile_batch.py m3500 city10000 sphere2500 garage

Each stage function of the solver is wrapped with a wall-clock accumulator (exclusive time:
a stage called from inside another is not counted twice), ``optimize`` runs ``--repeat``
times with the bench's stopping rule (``relative_tolerance=1e-6``) and the run with the
smallest total is printed, in milliseconds. ``--kernels numpy|compiled|auto`` chooses the
per-edge kernels (:mod:`graph_slam_backend.solver.kernel_dispatch`); the choice is made
before the first timed run. "other" is the rest of ``optimize``: Python glue,
the objective, retractions and the numpy calls not wrapped here.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO_ROOT = BENCH_DIR.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

limit_blas_threads(1)

from graph_slam_backend.io.g2o import read_g2o  # noqa: E402
from graph_slam_backend.solver import (  # noqa: E402
    complex_stage,
    initialization,
    kernel_dispatch,
    linear_solvers,
    linearization,
    optimizer,
)

DATASETS = REPO_ROOT.parent / "shared" / "datasets"

#: (module, attribute, stage name): what is timed.
STAGES = [
    (optimizer, "block_structure", "pattern"),
    (optimizer, "expand_pattern", "pattern"),
    (initialization, "expand_pattern", "pattern"),
    (complex_stage, "expand_pattern", "pattern"),
    (optimizer, "node_ordering", "ordering (AMD on poses)"),
    (linear_solvers.CholmodCholesky, "analyze", "analyze (cvxopt matrix + symbolic)"),
    (linear_solvers.ScipyCholesky, "analyze", "analyze (cvxopt matrix + symbolic)"),
    (linear_solvers.CholmodCholesky, "factorize", "numeric factorization"),
    (linear_solvers.ScipyCholesky, "factorize", "numeric factorization"),
    (linear_solvers.CholmodCholesky, "solve", "triangular solves"),
    (linear_solvers.ScipyCholesky, "solve", "triangular solves"),
    (linearization, "evaluate", "errors (+3D Jacobians)"),
    (linearization, "linearize", "Jacobians (2D; 3D with the compiled loops)"),
    (linearization, "hessian_values", "H blocks + fill H"),
    (linearization, "gradient_values", "b blocks + fill b"),
    (linearization, "weighted_squares", "chi2"),
    (optimizer, "retract", "retract"),
    (initialization, "rotation_problem", "chordal: problems and projection"),
    (initialization, "translation_problem", "chordal: problems and projection"),
    (initialization, "translation_laplacian_problem", "chordal: problems and projection"),
    (initialization, "rotations_from", "chordal: problems and projection"),
    (initialization, "planar_chordal", "chordal: problems and projection"),
    (initialization, "hessian_values", "chordal: blocks and fill"),
    (initialization, "gradient_values", "chordal: blocks and fill"),
    (complex_stage.ComplexStage, "solve", "chordal: blocks and fill"),
]


class Clock:
    """Exclusive wall time per stage name."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = defaultdict(float)
        self._stack: list[list[float]] = []

    def wrap(self, fn, name: str):  # noqa: ANN001, ANN201 - any callable
        """Return ``fn`` timed under ``name``."""
        def timed(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            self._stack.append([0.0])
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                inner = self._stack.pop()[0]
                self.totals[name] += elapsed - inner
                if self._stack:
                    self._stack[-1][0] += elapsed
        return timed


def install(clock: Clock) -> None:
    """Wrap every stage in :data:`STAGES`."""
    for owner, attribute, name in STAGES:
        setattr(owner, attribute, clock.wrap(getattr(owner, attribute), name))


def profile(name: str, repeat: int, linear_solver: str) -> tuple[float, dict[str, float], int]:
    """Return the best total time, its stage times (ms) and the iterations."""
    graph = read_g2o(str(DATASETS / f"{name}.g2o"))
    config = optimizer.SolverConfig(relative_tolerance=1e-6, linear_solver=linear_solver)
    best: tuple[float, dict[str, float], int] | None = None
    for _ in range(repeat):
        clock = Clock()
        install(clock)
        start = time.perf_counter()
        result = optimizer.optimize(graph, config)
        total = (time.perf_counter() - start) * 1e3
        uninstall()
        stages = {k: v * 1e3 for k, v in clock.totals.items()}
        if best is None or total < best[0]:
            best = (total, stages, result.iterations)
    return best


_ORIGINALS = {(owner, attribute): getattr(owner, attribute) for owner, attribute, _ in STAGES}


def uninstall() -> None:
    """Restore the stage functions."""
    for (owner, attribute), fn in _ORIGINALS.items():
        setattr(owner, attribute, fn)


def main(argv: list[str] | None = None) -> int:
    """Profile the named datasets and print one table per dataset."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="+")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--linear-solver", default="auto", choices=("auto", "scipy", "cholmod"))
    parser.add_argument("--kernels", default=None, choices=kernel_dispatch.MODES,
                        help="per-edge kernels (default: GRAPH_SLAM_BACKEND_KERNELS, else auto)")
    args = parser.parse_args(argv)
    if args.kernels is not None:
        kernel_dispatch.select_kernels(args.kernels)
    status = kernel_dispatch.kernel_status()  # decided before any timing
    print(f"kernels: {status['active']} (mode {status['mode']}: {status['reason']})")
    for name in args.names:
        total, stages, iterations = profile(name, args.repeat, args.linear_solver)
        print(f"\n{name}: {total:.1f} ms, {iterations} iterations (best of {args.repeat})\n")
        print("| stage | ms | share |\n|---|---:|---:|")
        for stage, ms in sorted(stages.items(), key=lambda kv: -kv[1]):
            print(f"| {stage} | {ms:.1f} | {ms / total:.0%} |")
        other = total - sum(stages.values())
        print(f"| other | {other:.1f} | {other / total:.0%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
