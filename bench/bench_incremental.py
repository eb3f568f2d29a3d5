"""Benchmark: city10000 and sphere2500 streamed through our back-end beside GTSAM iSAM2.

Not a test; CI never runs it.  From the repository root::

    .venv/bin/python bench/bench_incremental.py --json /tmp/inc.json --plot /tmp/inc.png
    .venv/bin/python bench/bench_incremental.py --max-poses 2000               # quick run
    .venv/bin/python bench/bench_incremental.py --datasets sphere2500 --set max_iterations=3

One process; per dataset (2D or 3D g2o file, vertex ids ``0..N-1``), one loop over ticks
in which both solvers get the same data (``bench/incremental_feeds.py``):

1. **ours**: :class:`graph_slam_backend.backend.facade.Backend` gets, per vertex, one
   odometry message (``odometry_covariance: delta``; every message a keyframe) and, right
   after it, the loop closures whose newer vertex it is.  Every ``--every`` keyframes (and
   at the end) one tick: ``prepare_optimization`` + ``run_optimization`` +
   ``apply_optimization``, timed together.  The back-end's defaults apply (iterations,
   gate, solver) apart from the stream settings and ``--set NAME=VALUE``.  After the
   stream one refinement (``optimize_now`` if the graph changed, else a forced
   ``run_optimization`` of a fresh snapshot), timed separately.
2. **iSAM2**: ``gtsam.ISAM2`` gets, per tick, one ``update`` with the same new poses and
   all their factors (odometry and closures; initial values composed from its estimate of
   the previous tick's last pose), then one ``calculateEstimate``; tick time = both.
3. **untimed evaluation per tick**: on the prefix graph (the first k vertices and the
   edges among them) the chi2 of both estimates and the converged chi2 (batch
   :func:`graph_slam_backend.solver.optimizer.optimize` warm-started from our estimate,
   tight tolerance), all with our :func:`graph_slam_backend.solver.residuals.chi2`.

Report: markdown on stdout, progress on stderr, ``--json`` raw numbers, ``--plot`` the
per-tick wall time against keyframes.  Deterministic apart from the times.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

BLAS_AT_START = limit_blas_threads(1)  # before numpy loads: the variables still count

import argparse  # noqa: E402
import cProfile  # noqa: E402
import dataclasses  # noqa: E402
import importlib.metadata  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402
from incremental_feeds import (  # noqa: E402
    Isam2Feed,
    IsamTick,
    OursFeed,
    OursTick,
    Stream,
    backend_config,
    build_messages,
    check_readg2o_factors,
    gtsam_factors,
    gtsam_values,
    load_stream,
    override_argument,
    prefix_graph,
    tick_boundaries,
)

from graph_slam_backend.geometry import group, se2, se3  # noqa: E402
from graph_slam_backend.graph.pose_graph import PoseGraph  # noqa: E402
from graph_slam_backend.params.config import BackendConfig  # noqa: E402
from graph_slam_backend.solver.optimizer import SolverConfig, optimize  # noqa: E402
from graph_slam_backend.solver.residuals import chi2  # noqa: E402

DATASET_DIR = REPO.parent / "shared" / "datasets"
DEFAULT_DATASETS = ("city10000", "sphere2500")
TARGET_P95_MS = 50.0
TARGET_FINAL_REL = 1e-6
TARGET_EXCESS = 0.10
GROWTH_FRACTIONS = (0.1, 0.25, 0.5, 0.75, 1.0)
#: The untimed per-tick "converged" solve: warm start from our estimate, tight tolerance.
#: ``max_iterations`` of the full re-solve reference: the parameter table's default.
DEFAULT_MAX_ITERATIONS = next(f.default for f in dataclasses.fields(BackendConfig)
                              if f.name == "max_iterations")
CONVERGED_CONFIG = SolverConfig(initialization="none", max_iterations=50,
                                relative_tolerance=1e-12)


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ checks
def compare_graphs(ours: PoseGraph, reference: PoseGraph) -> dict[str, float]:
    """How exactly the back-end's graph reproduces the file's edges (2D or 3D).

    Edges are matched after sorting both by ``(i, j, measurement)``; a loop edge with
    ``i > j`` in the file is not matched (the back-end stores it inverted).  The
    measurement difference is ``between(ours, file)`` as (t, rotation vector).

    Returns
    -------
    dict
        ``edges_ours``, ``edges_file``, ``max_abs_measurement_diff`` and
        ``max_rel_information_diff`` (Frobenius, relative to the file's); NaN when the
        edge sets differ in size or endpoints.
    """
    out = {"edges_ours": float(ours.num_edges), "edges_file": float(reference.num_edges),
           "max_abs_measurement_diff": math.nan, "max_rel_information_diff": math.nan}
    if ours.num_edges != reference.num_edges or ours.num_edges == 0:
        return out

    def order(g: PoseGraph) -> np.ndarray:
        m = g.measurements
        return np.lexsort((m[:, 2], m[:, 1], m[:, 0], g.edge_j, g.edge_i))

    a, b = order(ours), order(reference)
    if not (np.array_equal(ours.edge_i[a], reference.edge_i[b])
            and np.array_equal(ours.edge_j[a], reference.edge_j[b])):
        return out
    d = group(ours.dim).between(ours.measurements[a], reference.measurements[b])
    if ours.dim == 2:
        d[:, 2] = se2.wrap_angle(d[:, 2])
    else:
        d = np.concatenate([d[:, :3], se3.to_rotation_vector(d[:, 3:])], axis=1)
    info_a, info_b = ours.information[a], reference.information[b]
    rel = np.linalg.norm(info_a - info_b, axis=(1, 2)) / np.linalg.norm(info_b, axis=(1, 2))
    out["max_abs_measurement_diff"] = float(np.abs(d).max())
    out["max_rel_information_diff"] = float(rel.max())
    return out


def gtsam_cost_check(stream: Stream, poses: np.ndarray) -> dict[str, float]:
    """2 x GTSAM's error of the bench's factors and of ``readG2o``'s at ``poses`` vs our chi2."""
    import gtsam

    values = gtsam_values(poses, stream.dim)
    graph = gtsam.NonlinearFactorGraph()
    for f in gtsam_factors(stream.graph):
        graph.add(f)
    read, _ = gtsam.readG2o(str(stream.path), stream.dim == 3)
    keep = gtsam.NonlinearFactorGraph()
    for k in range(read.size()):
        if max(read.at(k).keys()) < stream.num_poses:
            keep.add(read.at(k))
    return {"ours": chi2(stream.graph, poses), "bench_factors": 2.0 * graph.error(values),
            "readg2o_factors": 2.0 * keep.error(values)}


# ------------------------------------------------------------------------------ the run
@dataclass
class TickScore:
    """Untimed evaluation after one tick, on the prefix graph of ``keyframes`` vertices."""

    keyframes: int
    chi2_ours: float
    chi2_isam2: float
    chi2_converged: float
    converged_iterations: int


@dataclass
class ResolveTick:
    """The reference at one tick: a full batch re-solve of the tick's snapshot (timed alone)."""

    keyframes: int
    wall_ms: float
    cpu_ms: float
    iterations: int
    status: str
    chi2_final: float


def full_resolve(snapshot: object) -> ResolveTick:
    """Today's full re-solve of a tick: batch ``optimize`` of the snapshot's graph.

    The snapshot holds the graph at the pre-tick estimate (``run_optimization`` does not
    modify it); the settings are those ``run_optimization`` used before the incremental
    work: warm start, the configuration's algorithm and kernels, the table's default
    ``max_iterations``, the library's tolerance.  No consistency gate (nothing is rejected
    on these files).
    """
    sc = snapshot.solver_config
    config = SolverConfig(algorithm=sc.algorithm, max_iterations=DEFAULT_MAX_ITERATIONS,
                          initialization="none", kernels=sc.kernels)
    w0, c0 = time.perf_counter(), time.process_time()
    res = optimize(snapshot.graph, config)
    w1, c1 = time.perf_counter(), time.process_time()
    return ResolveTick(snapshot.graph.num_poses, 1e3 * (w1 - w0), 1e3 * (c1 - c0),
                       res.iterations, str(res.status), res.chi2_final)


@dataclass
class DatasetRun:
    """Everything measured on one dataset."""

    name: str
    stream: Stream
    settings: dict[str, object]
    isam2_params: str = ""
    ours: list[OursTick] = field(default_factory=list)
    isam2: list[IsamTick] = field(default_factory=list)
    resolve: list[ResolveTick] = field(default_factory=list)
    scores: list[TickScore] = field(default_factory=list)
    refinement: OursTick | None = None
    refinement_how: str = ""
    batch: dict[str, object] = field(default_factory=dict)
    final: dict[str, float] = field(default_factory=dict)
    checks: dict[str, object] = field(default_factory=dict)
    feed: dict[str, float] = field(default_factory=dict)
    profile: str | None = None


def score_tick(stream: Stream, k: int, ours: np.ndarray, isam2: np.ndarray | None,
               converge: bool) -> TickScore:
    """chi2 of both estimates and the converged chi2 on the prefix graph of ``k`` vertices."""
    graph = prefix_graph(stream.graph, k, ours)
    chi2_ours = chi2(graph, ours)
    chi2_isam2 = chi2(graph, isam2) if isam2 is not None else math.nan
    chi2_conv, iterations = math.nan, 0
    if converge:
        res = optimize(graph, CONVERGED_CONFIG)
        chi2_conv, iterations = chi2(graph, res.poses), res.iterations
    return TickScore(k, chi2_ours, chi2_isam2, chi2_conv, iterations)


def run_batch(stream: Stream) -> dict[str, object]:
    """The batch reference: ``optimize(file graph, SolverConfig())`` (chordal start)."""
    w0 = time.perf_counter()
    res = optimize(stream.graph, SolverConfig())
    return {"chi2": chi2(stream.graph, res.poses), "status": str(res.status),
            "iterations": res.iterations, "time_s": time.perf_counter() - w0,
            "poses": res.poses}


def _progress(name: str, run: DatasetRun) -> None:
    o = run.ours[-1]
    text = f"  {name}: {o.keyframes} kf, ours {o.wall_ms:.1f} ms ({o.iterations} it, {o.status})"
    if run.isam2:
        text += f", iSAM2 {run.isam2[-1].wall_ms:.1f} ms"
    if run.resolve:
        text += f", full re-solve {run.resolve[-1].wall_ms:.1f} ms"
    s = run.scores[-1]
    text += f"; chi2 ours {s.chi2_ours:.6g}, iSAM2 {s.chi2_isam2:.6g}, conv {s.chi2_converged:.6g}"
    _log(text)


def run_dataset(path: Path, args: argparse.Namespace) -> DatasetRun:
    """Stream one file through both solvers, tick by tick, and score every tick."""
    name = path.stem
    _log(f"{name}: reading {path}")
    stream = load_stream(path, args.max_poses)
    msgs = build_messages(stream)
    ours = OursFeed(stream, msgs, dict(args.set))
    isam = None if args.skip_isam2 else Isam2Feed(
        stream, args.isam2_relinearize_threshold, args.isam2_relinearize_skip)
    run = DatasetRun(name=name, stream=stream, settings=ours.settings,
                     isam2_params=isam.params if isam else "")
    _log(f"{name}: batch optimize")
    run.batch = run_batch(stream)
    _log(f"{name}: streaming, a tick every {args.every} keyframes")
    for k in tick_boundaries(stream.num_poses, args.every):
        ours.feed(k)
        run.ours.append(ours.tick())
        if isam is not None:
            run.isam2.append(isam.tick(k))
        if not args.skip_full_resolve:
            run.resolve.append(full_resolve(ours.last_snapshot))
        run.scores.append(score_tick(stream, k, ours.poses(),
                                     isam.poses() if isam else None, not args.skip_converged))
        if len(run.ours) % 10 == 0 or k == stream.num_poses:
            _progress(name, run)
    if args.profile and ours.last_snapshot is not None:
        run.profile = profile_run(ours.last_snapshot, args.profile_top)
    run.refinement, run.refinement_how = ours.refine()
    poses = ours.poses()
    run.final = {"ours": _chi2_or_nan(stream.graph, poses),
                 "ours_before_refinement": run.scores[-1].chi2_ours,
                 "isam2": chi2(stream.graph, isam.poses()) if isam else math.nan}
    run.feed = {"wall_s": ours.feed_wall_s, "cpu_s": ours.feed_cpu_s,
                "messages": stream.num_messages,
                "closures_accepted": ours.closures_accepted,
                "closures_rejected": ours.closures_rejected}
    run.checks = {"keyframes": ours.backend.num_keyframes,
                  "graph": compare_graphs(ours.backend.graph, stream.graph),
                  "counters": {k: v for k, v in ours.backend.counters.items() if v}}
    if isam is not None:
        run.checks["readg2o"] = check_readg2o_factors(stream)
        run.checks["gtsam_cost_at_batch_optimum"] = gtsam_cost_check(stream, run.batch["poses"])
    return run


def _chi2_or_nan(graph: PoseGraph, poses: np.ndarray) -> float:
    return chi2(graph, poses) if poses.shape[0] == graph.num_poses else math.nan


def profile_run(snapshot: object, top: int) -> str:
    """cProfile one more ``run_optimization`` of the last tick's snapshot (pure: same work)."""
    from graph_slam_backend.backend import run_optimization

    profiler = cProfile.Profile()
    profiler.enable()
    run_optimization(snapshot)
    profiler.disable()
    buffer = io.StringIO()
    stats = pstats.Stats(profiler, stream=buffer)
    stats.sort_stats("tottime").print_stats(top)
    return buffer.getvalue()


# ------------------------------------------------------------------------------ report
def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def _rel(a: float, b: float) -> float:
    return (a - b) / b if b else math.nan


def excesses(run: DatasetRun, which: str, after: int) -> tuple[np.ndarray, np.ndarray]:
    """``chi2 / chi2_converged - 1`` of ``which`` at the ticks past ``after`` keyframes."""
    kept = [s for s in run.scores if s.keyframes > after]
    values = np.array([getattr(s, f"chi2_{which}") / s.chi2_converged - 1.0 for s in kept])
    return values, np.array([s.keyframes for s in kept], dtype=np.int64)


def max_excess(run: DatasetRun, which: str, after: int) -> tuple[float, int]:
    """Max of ``chi2 / chi2_converged - 1`` over the ticks past ``after`` keyframes, and where."""
    values, keyframes = excesses(run, which, after)
    if values.size == 0 or np.isnan(values).all():
        return math.nan, 0
    i = int(np.nanargmax(values))
    return float(values[i]), int(keyframes[i])


def _excess(value: float) -> str:
    """A relative chi2 excess: percent, or scientific when below 0.01 %."""
    return f"{value:+.2%}" if abs(value) >= 1e-4 else f"{value:+.1e}"


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


def _times(ticks: list) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([t.wall_ms for t in ticks], dtype=float),
            np.array([t.cpu_ms for t in ticks], dtype=float))


def dataset_table(run: DatasetRun, after: int) -> list[str]:
    """The table of one dataset: ours, iSAM2 and the full re-solve reference."""
    columns = [_times(run.ours), _times(run.isam2), _times(run.resolve)]
    lines = ["| | ours | iSAM2 | full re-solve (reference, untimed in ours) |",
             "|---|---:|---:|---:|"]

    def row(label: str, cells: list[str]) -> None:
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    def timed(label: str, stat) -> None:  # noqa: ANN001 - a function of (wall, cpu)
        row(label, [stat(w, c) if len(w) else "-" for w, c in columns])

    timed("ticks", lambda w, c: f"{len(w)}")
    timed("total wall s (ticks)", lambda w, c: f"{w.sum() / 1e3:.3f}")
    timed("total CPU s (ticks)", lambda w, c: f"{c.sum() / 1e3:.3f}")
    for q in (50, 95):
        timed(f"p{q} per tick wall ms", lambda w, c, q=q: f"{_pct(w, q):.1f}")
    timed("max per tick wall ms", lambda w, c: f"{w.max():.1f}")
    timed("p95 per tick CPU ms", lambda w, c: f"{_pct(c, 95):.1f}")
    if run.isam2:
        up = np.array([t.update_ms for t in run.isam2])
        est = np.array([t.estimate_ms for t in run.isam2])
        row("iSAM2 split: update / calculateEstimate, total s",
            ["-", f"{up.sum() / 1e3:.3f} / {est.sum() / 1e3:.3f}", "-"])
        row("iSAM2 split: p95 update / estimate ms",
            ["-", f"{_pct(up, 95):.1f} / {_pct(est, 95):.1f}", "-"])
    ref = run.refinement
    row("refinement after the stream, wall ms",
        [f"{ref.wall_ms:.1f} ({ref.iterations} it, {ref.status})", "none", "-"])
    batch = float(run.batch["chi2"])
    final = [run.final["ours"], run.final["isam2"]]
    row("final chi2 (file graph)", [f"{v:.6f}" for v in final] + ["-"])
    row("final chi2 vs batch optimum (rel)", [f"{_rel(v, batch):+.2e}" for v in final] + ["-"])
    peaks = [max_excess(run, w, after) for w in ("ours", "isam2")]
    row(f"max per-tick chi2 / converged - 1, after {after} kf (at kf)",
        [f"{_excess(v)} ({k})" for v, k in peaks] + ["-"])
    medians = [float(np.nanmedian(v)) if v.size and not np.isnan(v).all() else math.nan
               for v in (excesses(run, w, after)[0] for w in ("ours", "isam2"))]
    row(f"median per-tick chi2 / converged - 1, after {after} kf",
        [_excess(v) for v in medians] + ["-"])
    return lines


def targets(run: DatasetRun, after: int) -> list[str]:
    """The "Against the targets" lines of one dataset."""
    ow = np.array([t.wall_ms for t in run.ours])
    p95 = _pct(ow, 95)
    batch = float(run.batch["chi2"])
    rel = _rel(run.final["ours"], batch)
    excess, at = max_excess(run, "ours", after)
    lines = [f"- p95 per tick {p95:.1f} ms (every tick, the first of the stream too); target "
             f"<= {TARGET_P95_MS:.0f} ms: {_met(p95 <= TARGET_P95_MS)}"]
    if ow.size:  # nothing is loaded or compiled at the first use: it costs what the next do
        median = float(np.median(ow))
        lines.append(f"- first tick {ow[0]:.1f} ms, median {median:.1f} ms; target first <= "
                     f"2x median: {_met(ow[0] <= 2.0 * median)}")
    if run.isam2:
        total_i = sum(t.wall_ms for t in run.isam2)
        lines.append(f"- total {ow.sum() / 1e3:.2f} s vs iSAM2's {total_i / 1e3:.2f} s "
                     f"(ratio {ow.sum() / total_i:.2f}); target <= iSAM2's: "
                     f"{_met(ow.sum() <= total_i)}")
    lines.append(f"- final chi2 after refinement vs batch optimum: {rel:+.2e}; target |rel| <= "
                 f"{TARGET_FINAL_REL:g}: {_met(abs(rel) <= TARGET_FINAL_REL)}")
    lines.append(f"- per-tick chi2 within {TARGET_EXCESS:.0%} of converged after {after} kf: "
                 f"max {_excess(excess)} at {at} kf: {_met(excess <= TARGET_EXCESS)}")
    return lines


def growth_table(runs: list[DatasetRun]) -> list[str]:
    """Per-tick cost at 10/25/50/75/100 % of each stream, ours and iSAM2."""
    lines = ["| dataset | keyframes | edges | ours tick wall ms | ours CPU ms | ours iterations "
             "| iSAM2 tick wall ms (update + estimate) | full re-solve wall ms (iterations) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for run in runs:
        total = run.ours[-1].keyframes
        seen: set[int] = set()
        for frac in GROWTH_FRACTIONS:
            i = min(range(len(run.ours)),
                    key=lambda t: (abs(run.ours[t].keyframes - total * frac), t))
            if i in seen:
                continue
            seen.add(i)
            o = run.ours[i]
            isam = (f"{run.isam2[i].wall_ms:.1f} ({run.isam2[i].update_ms:.1f} + "
                    f"{run.isam2[i].estimate_ms:.1f})" if run.isam2 else "-")
            full = (f"{run.resolve[i].wall_ms:.1f} ({run.resolve[i].iterations})"
                    if run.resolve else "-")
            lines.append(f"| {run.name} | {o.keyframes} | {o.edges} | {o.wall_ms:.1f} | "
                         f"{o.cpu_ms:.1f} | {o.iterations} | {isam} | {full} |")
    return lines


def checks(run: DatasetRun) -> list[str]:
    """The input / setup checks of one dataset."""
    s, c, g = run.stream, run.checks, run.checks["graph"]
    ok = "ok" if c["keyframes"] == s.num_poses else "MISMATCH"
    lines = [
        f"- {run.name}: {s.num_poses} poses ({s.dim}D), {s.odom_edge.size} odometry edges, "
        f"{s.loop_edge.size} loop closures, {s.num_messages} messages",
        f"- back-end keyframes {c['keyframes']} (expected {s.num_poses}: {ok}); closures "
        f"accepted {run.feed['closures_accepted']}, rejected {run.feed['closures_rejected']}",
        f"- back-end graph vs file: {int(g['edges_ours'])} / {int(g['edges_file'])} edges, max "
        f"|measurement diff| {g['max_abs_measurement_diff']:.2e}, max relative information "
        f"diff {g['max_rel_information_diff']:.2e}",
        f"- batch optimum: {run.batch['status']}, {run.batch['iterations']} iterations, "
        f"{run.batch['time_s']:.2f} s, chi2 {run.batch['chi2']:.6f}",
        f"- ingestion (add_odometry + add_loop_closure): {run.feed['wall_s']:.2f} s wall, "
        f"{run.feed['cpu_s']:.2f} s CPU",
        f"- refinement: {run.refinement_how}",
    ]
    if "readg2o" in c:
        r, cost = c["readg2o"], c["gtsam_cost_at_batch_optimum"]
        lines.append(
            f"- gtsam.readG2o: {r['readg2o_factors']} factors ({r['readg2o_in_prefix']} among "
            f"the streamed poses) for {r['file_edges']} file edges, same endpoint pairs: "
            f"{r['same_pairs']}")
        lines.append(
            f"- cost at the batch optimum: our chi2 {cost['ours']:.4f}; 2 x GTSAM error of the "
            f"bench's factors {cost['bench_factors']:.4f}; of readG2o's own factors "
            f"{cost['readg2o_factors']:.4f} (so iSAM2 gets the bench's factors)")
    if c["counters"]:
        lines.append("- non-zero back-end counters: " + ", ".join(
            f"{k}={v}" for k, v in sorted(c["counters"].items())))
    return lines


def environment(blas_now: str) -> list[str]:
    """Header lines: CPU, cores, load, versions, BLAS threads, our linear solver."""
    import scipy

    from graph_slam_backend.solver.linear_solvers import make_linear_solver

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh
                        if ln.startswith("model name")), cpu)
    except OSError:
        pass
    versions = []
    for pkg in ("gtsam", "threadpoolctl"):
        try:
            versions.append(f"{pkg} {importlib.metadata.version(pkg)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{pkg} not installed")
    try:
        from threadpoolctl import threadpool_info

        pools = ", ".join(f"{p['internal_api']} {Path(p['filepath']).name}: "
                          f"{p['num_threads']}" for p in threadpool_info())
    except ImportError:
        pools = "threadpoolctl not installed"
    load = os.getloadavg()
    return [
        f"- cpu: {cpu}; usable cores: {len(os.sched_getaffinity(0))}",
        f"- load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}",
        f"- python {platform.python_version()}, numpy {np.__version__}, scipy "
        f"{scipy.__version__}, " + ", ".join(versions),
        f"- BLAS threads: at start ({BLAS_AT_START}); after importing scipy, gtsam and our "
        f"linear solver ({blas_now}); pools now: {pools}",
        f"- our linear_solver='auto': {make_linear_solver('auto').name}",
    ]


def format_report(args: argparse.Namespace, env: list[str], runs: list[DatasetRun]) -> str:
    """The markdown report."""
    after = args.excess_after
    lines = ["# Incremental: " + ", ".join(r.name for r in runs)
             + f" streamed, a tick every {args.every} keyframes", "", "## Environment", "",
             *env, "", "## Setup", ""]
    for run in runs:
        set_ = ", ".join(f"{k}={v!r}" for k, v in run.settings.items())
        lines.append(f"- {run.name}, ours: Backend({set_}), other parameters default")
    lines.append(f"- iSAM2: {runs[0].isam2_params}; prior on pose 0 (identity) sigma 1e-6; "
                 "one update + one calculateEstimate per tick" if not args.skip_isam2
                 else "- iSAM2: skipped")
    c = CONVERGED_CONFIG
    lines.append(f"- per-tick converged chi2: optimize(prefix graph at our estimate, "
                 f"initialization={c.initialization!r}, max_iterations={c.max_iterations}, "
                 f"relative_tolerance={c.relative_tolerance:g}), untimed")
    lines += ["", "## Checks", ""]
    for run in runs:
        lines += checks(run)
    for run in runs:
        lines += ["", f"## {run.name}", "", *dataset_table(run, after), "",
                  "Against the targets:", "", *targets(run, after)]
    lines += ["", "## Growth of the per-tick cost", "", *growth_table(runs)]
    for run in runs:
        if run.profile:
            lines += ["", f"## cProfile of run_optimization, {run.name}, last tick", "",
                      "```", run.profile.strip(), "```"]
    lines += ["", "- load average at the end: " + " ".join(f"{v:.2f}" for v in os.getloadavg())]
    return "\n".join(lines) + "\n"


def plot(runs: list[DatasetRun], path: Path) -> None:
    """Per-tick wall time against keyframes, ours and iSAM2, one panel per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(6 * len(runs), 4), squeeze=False)
    for ax, run in zip(axes[0], runs, strict=True):
        ax.plot([t.keyframes for t in run.ours], [t.wall_ms for t in run.ours], ".-",
                label="ours (prepare + run + apply)")
        if run.isam2:
            ax.plot([t.keyframes for t in run.isam2], [t.wall_ms for t in run.isam2], ".-",
                    label="iSAM2 (update + calculateEstimate)")
        if run.resolve:
            ax.plot([t.keyframes for t in run.resolve], [t.wall_ms for t in run.resolve], ":",
                    color="grey", label="full batch re-solve (reference)")
        ax.axhline(TARGET_P95_MS, color="grey", ls="--", lw=1, label="50 ms target")
        ax.set_title(f"{run.name}: a tick every {run.ours[0].keyframes} keyframes")
        ax.set_xlabel("keyframes")
        ax.set_ylabel("wall time per tick [ms]")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def to_json(args: argparse.Namespace, runs: list[DatasetRun]) -> dict[str, object]:
    """Raw numbers."""
    return {
        "args": {k: str(v) for k, v in vars(args).items()},
        "datasets": {run.name: {
            "settings": {k: str(v) for k, v in run.settings.items()},
            "isam2_params": run.isam2_params,
            "ours": [dataclasses.asdict(t) for t in run.ours],
            "isam2": [dataclasses.asdict(t) for t in run.isam2],
            "full_resolve": [dataclasses.asdict(t) for t in run.resolve],
            "scores": [dataclasses.asdict(s) for s in run.scores],
            "refinement": dataclasses.asdict(run.refinement), "refinement_how": run.refinement_how,
            "batch": {k: v for k, v in run.batch.items() if k != "poses"},
            "final": run.final, "checks": run.checks, "feed": run.feed,
        } for run in runs},
    }


# ------------------------------------------------------------------------------ main
def _dataset_path(text: str) -> Path:
    path = Path(text)
    return path if path.suffix == ".g2o" else DATASET_DIR / f"{text}.g2o"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datasets", nargs="+", type=_dataset_path,
                   default=[_dataset_path(d) for d in DEFAULT_DATASETS],
                   help="names in ../shared/datasets or .g2o paths (default: city10000 "
                        "sphere2500)")
    p.add_argument("--max-poses", type=int, default=None,
                   help="stream only the first N poses of each file (and the edges among them)")
    p.add_argument("--every", type=int, default=100, help="a tick every K keyframes (100)")
    p.add_argument("--set", action="append", default=[], type=override_argument,
                   metavar="NAME=VALUE",
                   help="override a BackendConfig field (repeatable; parsed by its type)")
    p.add_argument("--isam2-relinearize-threshold", type=float, default=0.1)
    p.add_argument("--isam2-relinearize-skip", type=int, default=1)
    p.add_argument("--skip-isam2", action="store_true", help="leave iSAM2 out")
    p.add_argument("--skip-converged", action="store_true",
                   help="no per-tick converged solve (the chi2 excess is then NaN)")
    p.add_argument("--skip-full-resolve", action="store_true",
                   help="no per-tick full batch re-solve reference (timed separately)")
    p.add_argument("--excess-after", type=int, default=1000,
                   help="judge the per-tick chi2 excess on ticks past this many keyframes")
    p.add_argument("--profile", action="store_true",
                   help="cProfile run_optimization of each dataset's last tick snapshot")
    p.add_argument("--profile-top", type=int, default=25)
    p.add_argument("--json", type=Path, default=None, help="also write raw numbers here")
    p.add_argument("--plot", type=Path, default=None, help="per-tick wall time plot (PNG)")
    args = p.parse_args(argv)
    if args.every < 1:
        p.error("--every must be >= 1")
    if args.max_poses is not None and args.max_poses < 2:
        p.error("--max-poses must be >= 2")
    for path in args.datasets:
        if not path.is_file():
            p.error(f"no such file: {path}")
    try:
        backend_config(2, dict(args.set))
    except ValueError as exc:  # ConfigError: a --set value the table refuses
        p.error(f"--set: {exc}")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the bench and print the report."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    import scipy.sparse.linalg  # noqa: F401  (every BLAS user loaded before the second cap)

    from graph_slam_backend.solver.linear_solvers import make_linear_solver

    make_linear_solver("auto")  # loads cvxopt's CHOLMOD when installed
    if not args.skip_isam2:
        import gtsam  # noqa: F401
    env = environment(limit_blas_threads(1))
    runs = [run_dataset(path, args) for path in args.datasets]
    print(format_report(args, env, runs))
    if args.json is not None:
        args.json.write_text(json.dumps(to_json(args, runs), indent=1, default=str) + "\n")
        _log(f"wrote {args.json}")
    if args.plot is not None:
        plot(runs, args.plot)
        _log(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
