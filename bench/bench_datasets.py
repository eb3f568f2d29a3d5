"""Benchmark our pose-graph optimizer beside g2o and GTSAM on the .g2o datasets.

Run from the repository root::

    .venv/bin/python bench/bench_datasets.py                 # every dataset
    .venv/bin/python bench/bench_datasets.py m3500 city10000 --repeat 3 --json out.json

All solvers run in this one process, one after the other. Times cover the optimization
only (file loading and result extraction are excluded); the reported time is the best
of ``--repeat`` runs. Every final estimate is also scored with our own
``graph_slam_backend.solver.residuals.chi2`` so the chi2 values are comparable across solvers.
See bench/README.md for the columns and for how each peer is configured.

OpenBLAS: if ``OPENBLAS_CORETYPE`` or ``OPENBLAS_L2_SIZE`` is set (some machines set them
for old OpenBLAS builds; they slow the OpenBLAS bundled with current numpy), the script
re-executes itself once without both, unless ``--keep-openblas-env`` is given. The header
says what was unset and which OpenBLAS kernel numpy then uses.
"""

from __future__ import annotations

import os
import sys

OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")
_UNSET_MARKER = "GSB_BENCH_UNSET_OPENBLAS"


def reexec_without_openblas_overrides(argv: list[str]) -> None:
    """Re-execute this script without the OpenBLAS override variables, if any is set.

    Must run before numpy is imported. The removed ``NAME=value`` pairs are passed on
    in ``GSB_BENCH_UNSET_OPENBLAS`` so the header can report them.

    Parameters
    ----------
    argv : list of str
        The command line (``sys.argv``).
    """
    if "--keep-openblas-env" in argv or _UNSET_MARKER in os.environ:
        return
    present = [name for name in OPENBLAS_VARS if name in os.environ]
    if not present:
        return
    env = {k: v for k, v in os.environ.items() if k not in OPENBLAS_VARS}
    env[_UNSET_MARKER] = ";".join(f"{name}={os.environ[name]}" for name in present)
    os.execve(sys.executable, [sys.executable, *argv], env)


if __name__ == "__main__":
    reexec_without_openblas_overrides(sys.argv)

import argparse  # noqa: E402
import ctypes  # noqa: E402
import glob  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

BENCH_DIR = Path(__file__).resolve().parent
REPO_ROOT = BENCH_DIR.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))
if str(BENCH_DIR) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

#: What limit_blas_threads did (before numpy loads; the header reports it).
BLAS_THREADS = limit_blas_threads(1)

import numpy as np  # noqa: E402
import peers  # noqa: E402

DEFAULT_DATASETS = REPO_ROOT.parent / "shared" / "datasets"

#: Our solver variants: name -> SolverConfig overrides (besides the stopping rule).
OUR_VARIANTS: dict[str, dict[str, object]] = {
    "ours": {},
    "ours-noinit": {"initialization": "none"},
    "ours-scipy": {"linear_solver": "scipy"},
}
#: Our command line, in a process of its own per run: ``optimize FILE --json`` with the
#: shared stopping rule; its own ``time_s`` is the time (the process wall time is noted).
CLI_VARIANT = "ours-cli"
ALL_SOLVERS = [*OUR_VARIANTS, CLI_VARIANT, *peers.PEERS]


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


@dataclass
class Row:
    """One (dataset, solver) result; ``None`` marks a value that does not apply."""

    dataset: str
    dim: int
    vertices: int
    edges: int
    solver: str
    status: str
    time_s: float | None = None
    times_s: list[float] = field(default_factory=list)
    ratio_ours: float | None = None
    iterations: int | None = None
    chi2_initial_own: float | None = None
    chi2_final_own: float | None = None
    chi2_final_ours: float | None = None
    rel_diff_g2o: float | None = None
    chi2_history: list[float] = field(default_factory=list)
    detail: str = ""
    notes: str = ""

    @property
    def converged(self) -> bool:
        """Whether the solver stopped on its convergence rule."""
        return self.status == "converged"


@dataclass
class DatasetInfo:
    """Per-dataset facts and the chi2 of the file's initial estimate."""

    name: str
    path: str
    dim: int
    vertices: int
    edges: int
    chi2_file_initial_ours: float | None = None
    chi2_file_initial_g2o: float | None = None
    reader_notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------
# Environment header
# --------------------------------------------------------------------------------------


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo (or platform.processor())."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def openblas_corenames() -> dict[str, str]:
    """OpenBLAS kernel ("core name") in use by each loaded OpenBLAS library.

    Uses threadpoolctl when it is installed; otherwise calls ``*get_corename*`` in the
    OpenBLAS libraries bundled with the numpy and scipy wheels through ctypes.

    Returns
    -------
    dict
        Library file name -> core name (e.g. ``SkylakeX``, ``Haswell``).
    """
    import scipy.linalg  # noqa: F401 - loads scipy's OpenBLAS too

    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        threadpool_info = None
    if threadpool_info is not None:
        return {
            Path(info["filepath"]).name: f"{info.get('architecture')} "
            f"({info.get('num_threads')} threads, {info.get('version')})"
            for info in threadpool_info()
            if info.get("internal_api") == "openblas"
        }
    found: dict[str, str] = {}
    for package in ("numpy", "scipy"):
        module = sys.modules[package]
        libdir = Path(module.__file__).resolve().parent.parent / f"{package}.libs"
        for lib_path in sorted(glob.glob(str(libdir / "lib*openblas*.so*"))):
            found[f"{package}: {Path(lib_path).name}"] = _corename_via_ctypes(lib_path)
    return found


def _corename_via_ctypes(lib_path: str) -> str:
    """Ask one OpenBLAS shared library for its core name."""
    lib = ctypes.CDLL(lib_path)
    for symbol in (
        "scipy_openblas_get_corename64_",
        "scipy_openblas_get_corename",
        "openblas_get_corename64_",
        "openblas_get_corename",
    ):
        func = getattr(lib, symbol, None)
        if func is not None:
            func.restype = ctypes.c_char_p
            return func().decode()
    return "unknown"


def our_linear_solver_info() -> str:
    """Describe which sparse linear solver our optimizer will use ("auto")."""
    try:
        import cvxopt.cholmod  # noqa: F401
    except ImportError:
        cholmod = "cvxopt.cholmod not importable"
    else:
        cholmod = "cvxopt.cholmod importable"
    try:
        from graph_slam_backend.solver.linear_solvers import make_linear_solver
    except ImportError as exc:
        return f"{cholmod}; graph_slam_backend.solver.linear_solvers missing ({exc})"
    return f"{cholmod}; linear_solver='auto' uses {make_linear_solver('auto').name!r}"


def environment() -> dict[str, object]:
    """Collect the facts printed in the header (and stored in the JSON)."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count()
    unset = os.environ.get(_UNSET_MARKER, "")
    still_set = {name: os.environ[name] for name in OPENBLAS_VARS if name in os.environ}
    return {
        "cpu": cpu_model(),
        "nproc": affinity,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": peers.package_version("scipy"),
        "g2opy": peers.package_version("g2opy"),
        "gtsam": peers.package_version("gtsam"),
        "cvxopt": peers.package_version("cvxopt"),
        "our_linear_solver": our_linear_solver_info(),
        "openblas_env_unset": unset or "none",
        "openblas_env_kept": still_set or "none",
        "openblas_core": openblas_corenames(),
        "blas_threads": BLAS_THREADS,
    }


def format_header(env: dict[str, object]) -> str:
    """Render the environment as markdown bullet lines."""
    lines = ["## Environment", ""]
    lines += [f"- {key}: {value}" for key, value in env.items()]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Our optimizer
# --------------------------------------------------------------------------------------


def our_config(overrides: dict[str, object], max_iterations: int, rel_tol: float) -> object:
    """Build a SolverConfig with the shared stopping rule and the variant's overrides."""
    from graph_slam_backend.solver.optimizer import SolverConfig

    return SolverConfig(max_iterations=max_iterations, relative_tolerance=rel_tol, **overrides)


def run_ours(solver: str, graph: object, config: object) -> peers.PeerResult:
    """Time one call of our ``optimize`` on ``graph`` (variant ``solver``)."""
    from graph_slam_backend.solver.optimizer import optimize

    start = time.perf_counter()
    res = optimize(graph, config)
    elapsed = time.perf_counter() - start
    return peers.PeerResult(
        solver=solver,
        time_s=elapsed,
        iterations=int(res.iterations),
        chi2_initial=float(res.chi2_initial),
        chi2_final=float(res.chi2_final),
        status=str(res.status),
        vertex_ids=None,
        poses=np.asarray(res.poses),
        chi2_history=[float(c) for c in res.chi2_history],
        detail=f"{getattr(res, 'algorithm', '?')}, init {getattr(res, 'initialization', '?')}, "
        f"{getattr(res, 'linear_solver', '?')}",
        notes=str(getattr(res, "message", "") or ""),
    )


def run_cli(path: Path, max_iterations: int, rel_tol: float) -> peers.PeerResult:
    """Run ``python -m graph_slam_backend.optimize`` on ``path`` once; its ``time_s``."""
    import subprocess
    import tempfile

    from graph_slam_backend.io.g2o import read_g2o

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.g2o"
        command = [sys.executable, "-m", "graph_slam_backend.optimize", str(path), "--json",
                   "-o", str(out), "--max-iterations", str(max_iterations),
                   "--relative-tolerance", repr(rel_tol)]
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, check=True)
        wall = time.perf_counter() - start
        report = json.loads(done.stdout)
        poses = np.asarray(read_g2o(str(out)).poses)
    return peers.PeerResult(
        solver=CLI_VARIANT, time_s=float(report["time_s"]), iterations=int(report["iterations"]),
        chi2_initial=float(report["chi2_initial"]), chi2_final=float(report["chi2_final"]),
        status=str(report["status"]), vertex_ids=None, poses=poses,
        chi2_history=[float(c) for c in report["chi2_history"]],
        detail=f"process wall {wall:.3f} s, {report['algorithm']}, "
        f"init {report['initialization']}, {report['linear_solver']}",
        notes="")


def align_poses(graph: object, vertex_ids: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Reorder a peer's poses (given by vertex id) into our graph's internal order."""
    ours = np.asarray(graph.vertex_ids)
    order = np.argsort(vertex_ids)
    pos = np.searchsorted(vertex_ids[order], ours)
    if np.any(pos >= vertex_ids.size) or np.any(vertex_ids[order][pos] != ours):
        raise ValueError("peer estimate lacks some of our vertices")
    return poses[order][pos]


# --------------------------------------------------------------------------------------
# Driving one dataset
# --------------------------------------------------------------------------------------


def count_elements(path: Path) -> tuple[int, int, int]:
    """Count (dim, vertices, edges) of a .g2o file without our parser."""
    vertices = edges = 0
    dim = 2
    with open(path, encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VERTEX_"):
                vertices += 1
                if line.startswith("VERTEX_SE3"):
                    dim = 3
            elif line.startswith("EDGE_"):
                edges += 1
    return dim, vertices, edges


def best_of(
    run: Callable[[], peers.PeerResult], repeat: int
) -> tuple[peers.PeerResult, list[float]]:
    """Run ``repeat`` times; return the fastest outcome and all times."""
    outcomes = [run() for _ in range(max(1, repeat))]
    best = min(outcomes, key=lambda o: o.time_s)
    return best, [o.time_s for o in outcomes]


def make_row(info: DatasetInfo, solver: str, outcome: peers.PeerResult, times: list[float],
             graph: object | None) -> Row:
    """Turn a run outcome into a table row, scoring its estimate with our chi2."""
    chi2_ours = None
    if graph is not None and outcome.poses is not None:
        from graph_slam_backend.solver.residuals import chi2

        poses = outcome.poses
        if outcome.vertex_ids is not None:
            poses = align_poses(graph, outcome.vertex_ids, poses)
        chi2_ours = float(chi2(graph, poses))
    return Row(
        dataset=info.name, dim=info.dim, vertices=info.vertices, edges=info.edges,
        solver=solver, status=outcome.status, time_s=outcome.time_s, times_s=times,
        iterations=outcome.iterations, chi2_initial_own=outcome.chi2_initial,
        chi2_final_own=outcome.chi2_final, chi2_final_ours=chi2_ours,
        chi2_history=outcome.chi2_history, detail=outcome.detail, notes=outcome.notes,
    )


class _Collect(logging.Handler):
    """A logging handler that keeps the formatted messages."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def load_ours(path: Path) -> tuple[object | None, list[str]]:
    """Read a dataset with our reader, keeping its warnings.

    Returns
    -------
    graph : PoseGraph or None
        None if the core is not importable (yet).
    notes : list of str
        The reader's warnings (e.g. information matrices it had to repair), or why
        the graph is None.
    """
    try:
        from graph_slam_backend.io.g2o import read_g2o
    except ImportError as exc:
        return None, [f"graph_slam_backend.io.g2o not importable: {exc}"]
    logger = logging.getLogger("graph_slam_backend")
    collect = _Collect()
    logger.addHandler(collect)
    try:
        graph = read_g2o(str(path))
    finally:
        logger.removeHandler(collect)
    return graph, collect.messages


def run_solver(solver: str, info: DatasetInfo, graph: object | None,
               args: argparse.Namespace) -> Row:
    """Run one solver on one dataset, catching its failures into the row."""
    path = Path(info.path)
    try:
        if solver in OUR_VARIANTS:
            if graph is None:
                return _skip_row(info, solver, "our core is not importable")
            try:
                config = our_config(OUR_VARIANTS[solver], args.max_iterations, args.rel_tol)
            except (ImportError, TypeError) as exc:
                return _skip_row(info, solver, str(exc))
            outcome, times = best_of(lambda: run_ours(solver, graph, config), args.repeat)
        elif solver == CLI_VARIANT:
            outcome, times = best_of(
                lambda: run_cli(path, args.max_iterations, args.rel_tol), args.repeat)
        else:
            if info.vertices > args.peer_max_vertices:
                return _skip_row(info, solver, f"> --peer-max-vertices {args.peer_max_vertices}")
            outcome, times = best_of(
                lambda: peers.PEERS[solver](path, args.max_iterations, args.rel_tol),
                args.repeat)
        return make_row(info, solver, outcome, times, graph)
    except Exception as exc:  # noqa: BLE001 - a bench keeps going past one solver's failure
        traceback.print_exc(file=sys.stderr)
        first_line = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
        return _skip_row(info, solver, f"{type(exc).__name__}: {first_line}", status="error")


def _skip_row(info: DatasetInfo, solver: str, why: str, status: str = "skipped") -> Row:
    """A row for a solver that did not run."""
    return Row(dataset=info.name, dim=info.dim, vertices=info.vertices, edges=info.edges,
               solver=solver, status=status, notes=why)


def fill_comparisons(rows: list[Row]) -> None:
    """Set ``ratio_ours`` (t_ours / t_row) and ``rel_diff_g2o`` on one dataset's rows.

    ``rel_diff_g2o`` is left unset when g2o failed or raised.
    """
    by_name = {row.solver: row for row in rows}
    ours = by_name.get("ours")
    g2o = by_name.get("g2o-gn")
    if g2o is not None and g2o.status not in ("converged", "max_iterations"):
        g2o = None  # a failed g2o run is no reference
    for row in rows:
        if ours and ours.time_s and row.time_s:
            row.ratio_ours = ours.time_s / row.time_s
        if g2o and g2o.chi2_final_ours and row.chi2_final_ours is not None:
            ref = g2o.chi2_final_ours
            row.rel_diff_g2o = (row.chi2_final_ours - ref) / ref


def bench_dataset(path: Path, args: argparse.Namespace) -> tuple[DatasetInfo, list[Row]]:
    """Run every selected solver on one dataset."""
    dim, n_vertices, n_edges = count_elements(path)
    info = DatasetInfo(name=path.stem, path=str(path), dim=dim, vertices=n_vertices,
                       edges=n_edges)
    graph, info.reader_notes = load_ours(path)
    if graph is None:
        print(f"  note: {info.reader_notes}; our solver skipped, peers not rescored",
              file=sys.stderr)
    else:
        from graph_slam_backend.solver.residuals import chi2

        info.chi2_file_initial_ours = float(chi2(graph))
    rows = []
    for solver in args.solvers:
        print(f"  {info.name}: {solver} ...", file=sys.stderr, flush=True)
        row = run_solver(solver, info, graph, args)
        if solver == "g2o-gn" and row.chi2_initial_own is not None:
            info.chi2_file_initial_g2o = row.chi2_initial_own
        rows.append(row)
    fill_comparisons(rows)
    return info, rows


# --------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------


def _fmt(value: float | int | None, spec: str) -> str:
    """Format a number, or '-' for None / non-finite."""
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return format(value, spec)


RESULT_COLUMNS = [
    "dataset", "solver", "time [s]", "ours/this", "iters", "chi2 init (own)",
    "chi2 final (own)", "chi2 final (ours)", "Δ vs g2o", "status", "setup",
]


def format_results(rows: list[Row]) -> str:
    """Render the result rows as a markdown table."""
    lines = ["| " + " | ".join(RESULT_COLUMNS) + " |",
             "|" + "|".join("---" if i < 2 or i >= 9 else "---:" for i in range(11)) + "|"]
    for r in rows:
        status = r.status if r.converged or not r.notes else f"{r.status} ({r.notes})"
        cells = [
            r.dataset, r.solver, _fmt(r.time_s, ".4g"), _fmt(r.ratio_ours, ".2f"),
            _fmt(r.iterations, "d"), _fmt(r.chi2_initial_own, ".6g"),
            _fmt(r.chi2_final_own, ".8g"), _fmt(r.chi2_final_ours, ".8g"),
            _fmt(r.rel_diff_g2o, "+.1e"), status, r.detail,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_peer_ratios(rows: list[Row]) -> str:
    """Render ours over the faster of g2o GN and GTSAM GN, in-process and as the CLI's time."""
    lines = ["| dataset | in-process [s] | CLI time_s [s] | CLI process wall [s] | faster peer "
             "| peer [s] | ratio in-process | ratio CLI |",
             "|---|---:|---:|---:|---|---:|---:|---:|"]
    for name in dict.fromkeys(r.dataset for r in rows):
        by_solver = {r.solver: r for r in rows if r.dataset == name}
        gn = [by_solver[s] for s in ("g2o-gn", "gtsam-gn") if s in by_solver
              and by_solver[s].time_s and by_solver[s].status in ("converged", "max_iterations")]
        ours, cli = by_solver.get("ours"), by_solver.get(CLI_VARIANT)
        if not gn or ours is None or cli is None or not ours.time_s or not cli.time_s:
            continue
        peer = min(gn, key=lambda r: r.time_s)
        wall = cli.detail.split(",")[0].removeprefix("process wall ").removesuffix(" s")
        lines.append(f"| {name} | {ours.time_s:.4f} | {cli.time_s:.4f} | {wall} | "
                     f"{peer.solver} | {peer.time_s:.4f} | {ours.time_s / peer.time_s:.2f} | "
                     f"{cli.time_s / peer.time_s:.2f} |")
    return "\n".join(lines)


def format_datasets(infos: list[DatasetInfo]) -> str:
    """Render the dataset facts (and the chi2 sanity check) as a markdown table."""
    lines = ["| dataset | dim | vertices | edges | chi2 initial (ours) | chi2 initial (g2o) "
             "| our reader's notes |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for d in infos:
        notes = "; ".join(n.replace("|", "/") for n in d.reader_notes)
        lines.append(
            f"| {d.name} | {d.dim}D | {d.vertices} | {d.edges} | "
            f"{_fmt(d.chi2_file_initial_ours, '.8g')} | {_fmt(d.chi2_file_initial_g2o, '.8g')} "
            f"| {notes} |")
    return "\n".join(lines)


def write_json(path: Path, env: dict[str, object], args: argparse.Namespace,
               infos: list[DatasetInfo], rows: list[Row]) -> None:
    """Store everything (without pose arrays) as JSON."""
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    doc = {
        "environment": env,
        "settings": settings,
        "datasets": [asdict(d) for d in infos],
        "results": [asdict(r) | {"converged": r.converged} for r in rows],
    }
    path.write_text(json.dumps(doc, indent=1, default=str) + "\n", encoding="utf-8")


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def select_datasets(directory: Path, names: list[str], skip: list[str],
                    max_vertices: int) -> list[Path]:
    """The .g2o files to run: all in ``directory`` or those named, minus skipped/large."""
    available = {p.stem: p for p in sorted(directory.glob("*.g2o"))}
    if names:
        unknown = [n for n in names if n.removesuffix(".g2o") not in available]
        if unknown:
            raise SystemExit(f"unknown dataset(s) {unknown}; have {sorted(available)}")
        chosen = [available[n.removesuffix(".g2o")] for n in names]
    else:
        chosen = list(available.values())
    skipped = {n.removesuffix(".g2o") for n in skip}
    out = []
    for path in chosen:
        if path.stem in skipped:
            continue
        if count_elements(path)[1] > max_vertices:
            print(f"skipping {path.stem}: more than --max-vertices {max_vertices}",
                  file=sys.stderr)
            continue
        out.append(path)
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("names", nargs="*", help="dataset names (file stems), default: all")
    p.add_argument("--datasets", type=Path, default=DEFAULT_DATASETS,
                   help=f"directory of .g2o files (default {DEFAULT_DATASETS})")
    p.add_argument("--solvers", nargs="+", default=ALL_SOLVERS, choices=ALL_SOLVERS,
                   metavar="SOLVER", help=f"solvers to run (default all: {' '.join(ALL_SOLVERS)})")
    p.add_argument("--repeat", type=int, default=1, help="runs per solver; best time kept")
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("--rel-tol", type=float, default=1e-6,
                   help="stop when the relative chi2 decrease is below this")
    p.add_argument("--skip", nargs="+", default=[], metavar="NAME", help="datasets to leave out")
    p.add_argument("--max-vertices", type=int, default=10**9,
                   help="leave out datasets with more vertices")
    p.add_argument("--peer-max-vertices", type=int, default=10**9,
                   help="run only our solver on datasets with more vertices")
    p.add_argument("--json", type=Path, help="also write all results to this JSON file")
    p.add_argument("--keep-openblas-env", action="store_true",
                   help="do not unset OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the markdown report."""
    args = parse_args(argv)
    paths = select_datasets(args.datasets, args.names, args.skip, args.max_vertices)
    env = environment()
    print(format_header(env), flush=True)
    infos: list[DatasetInfo] = []
    rows: list[Row] = []
    for path in paths:
        info, dataset_rows = bench_dataset(path, args)
        infos.append(info)
        rows.extend(dataset_rows)
    print("\n## Datasets\n\n" + format_datasets(infos))
    print(f"\n## Results (best of {args.repeat}; rel. tol {args.rel_tol:g}, "
          f"max {args.max_iterations} iterations)\n\n" + format_results(rows))
    if CLI_VARIANT in args.solvers:
        print("\n## Ours over the faster of g2o GN and GTSAM GN (in-process, and the CLI's "
              "time_s)\n\n" + format_peer_ratios(rows))
    if args.json:
        write_json(args.json, env, args, infos, rows)
        print(f"\nJSON written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
