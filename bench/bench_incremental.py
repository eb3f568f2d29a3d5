"""Benchmark: city10000 streamed pose by pose through our Backend and through GTSAM iSAM2.

Not a test; CI never runs it.  From the repository root::

    .venv/bin/python bench/bench_incremental.py                     # full city10000
    .venv/bin/python bench/bench_incremental.py --max-poses 2000    # quick run
    .venv/bin/python bench/bench_incremental.py --every 100 --max-iterations 10 --profile

One process, three parts, each fed from the same file:

1. **ours**: :class:`graph_slam_backend.backend.facade.Backend` is fed exactly as a front-end
   would feed it.  Vertex ``k`` becomes one odometry message at stamp
   ``1 s + k * 0.1 s`` (the back-end rejects stamp 0 as unset) whose pose is the
   composition of the file's odometry edges ``0 -> 1 -> ... -> k``
   (odom frame, starting at the identity), with ``odometry_covariance: delta``: the
   covariance of the motion since the previous message is the inverse of that edge's
   3x3 information, embedded at rows/cols (0, 1, 5) of the ROS 6x6
   (:func:`graph_slam_backend.noise.information.embed_2d`).  Keyframe thresholds are 0, so
   every message is a keyframe.  Every loop closure is sent right after the odometry
   message of its newer vertex, between the two vertex stamps, with the edge
   measurement as relative pose and its covariance along the axes of the older robot
   frame (the ROS convention the back-end expects).  Robust kernels are off.  Every
   ``--every`` keyframes, and once at the end if keyframes were added since, the
   back-end optimizes (warm start, ``max_iterations`` from the configuration).
2. **iSAM2**: ``gtsam.ISAM2`` gets one ``update`` per pose: the odometry
   ``BetweenFactorPose2`` and the loop closures that arrive with that pose (noise
   ``gtsam.noiseModel.Gaussian.Information`` of the file's information), a prior on
   pose 0, and an initial value for the new pose (the current estimate of the previous
   pose composed with the odometry measurement).
3. **batch**: :func:`graph_slam_backend.solver.optimizer.optimize` of the file (defaults), as the
   reference chi2.

All chi2 values are our :func:`graph_slam_backend.solver.residuals.chi2` on the file's graph
(2D, so every solver is scored on the same cost).  Times: ``time.perf_counter`` (wall)
and ``time.process_time`` (CPU of the whole process, all threads).  The feeding and the
optimizations are timed separately.  Prints a markdown report on stdout; progress goes
to stderr.  Nothing is random: the same file and options give the same graph, the same
iterations and the same chi2 on every run; only the times vary.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import importlib.metadata
import io
import json
import logging
import math
import os
import platform
import pstats
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from graph_slam_backend.backend.config import BackendConfig  # noqa: E402
from graph_slam_backend.backend.facade import (  # noqa: E402
    Backend,
    OptimizationSnapshot,
    run_optimization,
)
from graph_slam_backend.geometry import group, pose_to_pose7, se2  # noqa: E402
from graph_slam_backend.graph.pose_graph import PoseGraph  # noqa: E402
from graph_slam_backend.io.g2o import read_g2o  # noqa: E402
from graph_slam_backend.noise.information import embed_2d  # noqa: E402
from graph_slam_backend.noise.propagation import body_to_parent_covariance  # noqa: E402
from graph_slam_backend.solver.optimizer import SolverConfig, optimize  # noqa: E402
from graph_slam_backend.solver.residuals import chi2  # noqa: E402

DEFAULT_DATASET = REPO.parent / "shared" / "datasets" / "city10000.g2o"
STAMP_STEP_NS = 100_000_000  # 0.1 s between vertices
STAMP_BASE_NS = 1_000_000_000  # vertex 0 at 1 s: the back-end rejects stamp 0 (unset)
PRIOR_SIGMA = 1e-6  # iSAM2 prior on pose 0 (isotropic), as bench_datasets.py
TARGET_P95_MS = 50.0
TARGET_TOTAL_RATIO = 0.1


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ data
@dataclass
class Stream:
    """The file cut into what arrives with each vertex.

    Attributes
    ----------
    graph
        The file's graph restricted to the first ``num_poses`` vertices (for chi2).
    num_poses
        Vertices streamed.
    odom_meas, odom_info
        Odometry edge ``k -> k + 1``: measurement ``(N - 1, 3)``, information ``(N - 1, 3, 3)``.
    loop_i, loop_j, loop_meas, loop_info
        Every other edge, as in the file (``i`` may be above ``j``).
    loops_at
        For each vertex, the indices of the loop edges whose newer vertex it is (file order).
    """

    graph: PoseGraph
    num_poses: int
    odom_meas: np.ndarray
    odom_info: np.ndarray
    loop_i: np.ndarray
    loop_j: np.ndarray
    loop_meas: np.ndarray
    loop_info: np.ndarray
    loops_at: list[list[int]]

    @property
    def num_messages(self) -> int:
        """Odometry messages plus loop closures."""
        return self.num_poses + int(self.loop_i.shape[0])


def load_stream(path: Path, max_poses: int | None) -> Stream:
    """Read a 2D g2o file and split its edges into odometry and loop closures.

    The odometry edge of vertex ``k`` is the first edge ``k-1 -> k`` in the file; every
    other edge (including any further edge between consecutive vertices) is a loop closure.

    Parameters
    ----------
    path
        The ``.g2o`` file (2D, vertex ids ``0..N-1``).
    max_poses
        Stream only the first this many vertices (and the edges among them).

    Returns
    -------
    Stream
    """
    full = read_g2o(path)
    if full.dim != 2:
        raise SystemExit(f"{path}: this bench is 2D only")
    if not np.array_equal(full.vertex_ids, np.arange(full.num_poses)):
        raise SystemExit(f"{path}: vertex ids must be 0..N-1 in order")
    n = full.num_poses if max_poses is None else min(max_poses, full.num_poses)
    ei, ej = full.edge_i, full.edge_j
    keep = np.flatnonzero((ei < n) & (ej < n))
    graph = PoseGraph(2)
    graph.add_poses(full.poses[:n])
    graph.add_edges(ei[keep], ej[keep], full.measurements[keep], full.information[keep],
                    full.edge_kind[keep], check_definite=False)
    ei, ej = graph.edge_i, graph.edge_j
    odom_edge = np.full(n, -1, dtype=np.int64)
    for e in np.flatnonzero(ej == ei + 1)[::-1]:  # reversed: the first one in the file wins
        odom_edge[ej[e]] = e
    if (odom_edge[1:] < 0).any():
        missing = int(np.flatnonzero(odom_edge[1:] < 0)[0]) + 1
        raise SystemExit(f"{path}: no odometry edge {missing - 1} -> {missing}")
    is_odom = np.zeros(graph.num_edges, dtype=bool)
    is_odom[odom_edge[1:]] = True
    loops = np.flatnonzero(~is_odom)
    loops_at: list[list[int]] = [[] for _ in range(n)]
    newer = np.maximum(ei[loops], ej[loops])
    for k, v in enumerate(newer.tolist()):
        loops_at[v].append(k)
    return Stream(
        graph=graph, num_poses=n,
        odom_meas=graph.measurements[odom_edge[1:]].copy(),
        odom_info=graph.information[odom_edge[1:]].copy(),
        loop_i=ei[loops].copy(), loop_j=ej[loops].copy(),
        loop_meas=graph.measurements[loops].copy(),
        loop_info=graph.information[loops].copy(),
        loops_at=loops_at,
    )


@dataclass
class Messages:
    """Front-end messages, built before anything is timed.

    Attributes
    ----------
    stamps
        ``(N,)`` int nanoseconds.
    odom_pose7, odom_cov6
        Odometry message ``k``: ROS pose ``(N, 7)`` and covariance ``(N, 6, 6)``.
    closures
        Per vertex: ``(stamp_i, stamp_j, rel_pose7, cov6)`` of the closures sent after it.
    """

    stamps: list[int]
    odom_pose7: np.ndarray
    odom_cov6: np.ndarray
    closures: list[list[tuple[int, int, np.ndarray, np.ndarray]]]


def build_messages(stream: Stream) -> Messages:
    """What a front-end would publish for the stream.

    * Odometry pose ``O_k = O_{k-1} * z_{k-1,k}``, ``O_0`` = identity; its covariance
      (mode ``delta``) is ``inv(Omega_{k-1,k})`` embedded in the ROS 6x6 (message 0,
      which has no previous motion, carries the covariance of edge ``0 -> 1``).
    * Loop closure ``(i, j, z, Omega)`` with ``i < j``: stamps ``(t_i, t_j)``, relative
      pose ``z``.  The g2o error is in the frame of ``z`` (right perturbation), i.e. the
      body frame ``C = inv(Omega)``; a ROS pose covariance is along the axes of the parent
      (robot at ``t_i``), so the message carries ``diag(R_z, 1) C diag(R_z, 1)^T``.  The
      back-end rotates it back.  An edge with ``i > j`` is sent inverted: ``inv(z)``
      with body covariance ``Ad(z) C Ad(z)^T`` (first order).
    """
    n = stream.num_poses
    stamps = [STAMP_BASE_NS + k * STAMP_STEP_NS for k in range(n)]
    odom = np.zeros((n, 3))
    for k in range(1, n):
        odom[k] = se2.compose(odom[k - 1], stream.odom_meas[k - 1])
    cov3 = np.linalg.inv(stream.odom_info) if n > 1 else np.eye(3)[None] * 1e-4
    cov3 = 0.5 * (cov3 + np.swapaxes(cov3, 1, 2))
    odom_cov6 = embed_2d(np.concatenate([cov3[:1], cov3], axis=0)[:n])
    closures: list[list[tuple[int, int, np.ndarray, np.ndarray]]] = [[] for _ in range(n)]
    for v in range(n):
        for e in stream.loops_at[v]:
            i, j = int(stream.loop_i[e]), int(stream.loop_j[e])
            z = stream.loop_meas[e]
            c_body = np.linalg.inv(stream.loop_info[e])
            if i > j:
                ad = group(2).adjoint(z)
                c_body = ad @ c_body @ ad.T
                z = se2.inverse(z)
                i, j = j, i
            c_parent = body_to_parent_covariance(c_body, z, 2)
            c_parent = 0.5 * (c_parent + c_parent.T)
            closures[v].append((stamps[i], stamps[j], pose_to_pose7(z, 2), embed_2d(c_parent)))
    return Messages(stamps, pose_to_pose7(odom, 2), odom_cov6, closures)


# ------------------------------------------------------------------------------ ours
@dataclass
class OptRun:
    """One back-end optimization (prepare + run + apply)."""

    keyframes: int
    edges: int
    wall_ms: float
    cpu_ms: float
    prepare_ms: float
    solve_ms: float
    apply_ms: float
    iterations: int
    status: str
    chi2_initial: float
    chi2_final: float
    linear_solver: str


@dataclass
class OursResult:
    """Outcome of streaming through the back-end."""

    runs: list[OptRun] = field(default_factory=list)
    feed_wall_s: float = 0.0
    feed_cpu_s: float = 0.0
    messages: int = 0
    keyframes: int = 0
    closures_accepted: int = 0
    closures_rejected: int = 0
    poses: np.ndarray | None = None
    graph_check: dict[str, float] = field(default_factory=dict)
    kernel_settings: dict[str, str] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)
    last_snapshot: OptimizationSnapshot | None = None


def backend_config(max_iterations: int) -> tuple[BackendConfig, dict[str, str]]:
    """The back-end configuration of the bench and the robust-kernel fields it set.

    Every message is a keyframe (thresholds 0, no time criterion), ``delta`` odometry
    covariance, unbounded odometry history.  Any configuration field whose name contains
    ``kernel`` and that accepts ``'none'`` is set to ``'none'`` (robust kernels off),
    so the bench works before and after the kernel parameters exist.
    """
    names = {f.name: f for f in dataclasses.fields(BackendConfig)}
    kernels: dict[str, str] = {}
    for name, f in names.items():
        if "kernel" in name and "none" in (f.metadata.get("choices") or ()):
            kernels[name] = "none"
    config = BackendConfig(
        mode="2d",
        keyframe_distance=0.0,
        keyframe_angle=0.0,
        keyframe_time=0.0,
        odometry_covariance="delta",
        odometry_history_seconds=math.inf,
        max_iterations=max_iterations,
        **kernels,
    )
    return config, kernels


def _timed_optimization(backend: Backend) -> tuple[OptRun, OptimizationSnapshot]:
    w0, c0 = time.perf_counter(), time.process_time()
    snapshot = backend.prepare_optimization()
    w1 = time.perf_counter()
    result = run_optimization(snapshot)
    w2 = time.perf_counter()
    summary = backend.apply_optimization(snapshot, result)
    w3, c3 = time.perf_counter(), time.process_time()
    if not summary.accepted:
        _log(f"  warning: optimization at {summary.keyframes} keyframes not applied "
             f"({summary.status}: {summary.message})")
    run = OptRun(
        keyframes=summary.keyframes, edges=summary.edges,
        wall_ms=1e3 * (w3 - w0), cpu_ms=1e3 * (c3 - c0),
        prepare_ms=1e3 * (w1 - w0), solve_ms=1e3 * (w2 - w1), apply_ms=1e3 * (w3 - w2),
        iterations=summary.iterations, status=summary.status,
        chi2_initial=summary.chi2_initial, chi2_final=summary.chi2_final,
        linear_solver=result.linear_solver,
    )
    return run, snapshot


def stream_ours(stream: Stream, msgs: Messages, every: int, max_iterations: int
                ) -> OursResult:
    """Feed the messages to a :class:`Backend`, optimizing every ``every`` keyframes."""
    config, kernels = backend_config(max_iterations)
    backend = Backend(config)
    out = OursResult(kernel_settings=kernels)
    feed_wall = feed_cpu = 0.0
    accepted = rejected = 0
    n = stream.num_poses
    last_optimized = 0
    for k in range(n):
        w0, c0 = time.perf_counter(), time.process_time()
        backend.add_odometry(msgs.stamps[k], msgs.odom_pose7[k], msgs.odom_cov6[k])
        for ti, tj, z7, c6 in msgs.closures[k]:
            if backend.add_loop_closure(ti, tj, z7, c6).accepted:
                accepted += 1
            else:
                rejected += 1
        feed_wall += time.perf_counter() - w0
        feed_cpu += time.process_time() - c0
        if (k + 1) % every == 0:
            run, out.last_snapshot = _timed_optimization(backend)
            out.runs.append(run)
            last_optimized = k + 1
            if len(out.runs) % 10 == 0:
                _log(f"  ours: {run.keyframes} keyframes, run {run.wall_ms:.1f} ms "
                     f"({run.iterations} it, {run.status})")
    if last_optimized != n:
        run, out.last_snapshot = _timed_optimization(backend)
        out.runs.append(run)
    out.feed_wall_s, out.feed_cpu_s = feed_wall, feed_cpu
    out.messages = stream.num_messages
    out.keyframes = backend.num_keyframes
    out.closures_accepted, out.closures_rejected = accepted, rejected
    out.poses = backend.keyframe_poses()
    out.counters = backend.counters
    out.graph_check = compare_graphs(backend.graph, stream.graph)
    return out


def compare_graphs(ours: PoseGraph, reference: PoseGraph) -> dict[str, float]:
    """How exactly the back-end's graph reproduces the file's edges.

    Edges are matched after sorting both by ``(i, j, measurement)``; a loop edge with
    ``i > j`` in the file is not matched (the back-end stores it inverted).

    Returns
    -------
    dict
        ``edges_ours``, ``edges_file``, ``max_abs_measurement_diff`` and
        ``max_rel_information_diff`` (Frobenius, relative to the file's); NaN when the
        edge sets differ in size or endpoints.
    """
    out = {"edges_ours": float(ours.num_edges), "edges_file": float(reference.num_edges),
           "max_abs_measurement_diff": math.nan, "max_rel_information_diff": math.nan}
    if ours.num_edges != reference.num_edges:
        return out

    def order(g: PoseGraph) -> np.ndarray:
        m = g.measurements
        return np.lexsort((m[:, 2], m[:, 1], m[:, 0], g.edge_j, g.edge_i))

    a, b = order(ours), order(reference)
    if not (np.array_equal(ours.edge_i[a], reference.edge_i[b])
            and np.array_equal(ours.edge_j[a], reference.edge_j[b])):
        return out
    dm = ours.measurements[a] - reference.measurements[b]
    dm[:, 2] = se2.wrap_angle(dm[:, 2])
    info_a, info_b = ours.information[a], reference.information[b]
    rel = np.linalg.norm(info_a - info_b, axis=(1, 2)) / np.linalg.norm(info_b, axis=(1, 2))
    out["max_abs_measurement_diff"] = float(np.abs(dm).max()) if dm.size else 0.0
    out["max_rel_information_diff"] = float(rel.max()) if rel.size else 0.0
    return out


# ------------------------------------------------------------------------------ iSAM2
@dataclass
class IsamResult:
    """Outcome of streaming through iSAM2."""

    update_wall_ms: np.ndarray
    update_cpu_ms: np.ndarray
    other_wall_s: float
    poses: np.ndarray
    params: str


def stream_isam2(stream: Stream, relinearize_threshold: float, relinearize_skip: int
                 ) -> IsamResult:
    """One ``ISAM2.update`` per pose; returns the per-update times and final estimate.

    The factors are built before streaming.  Timed per update: the ``update`` call only;
    reading the previous pose's estimate for the new initial value
    (``calculateEstimatePose2``) is measured separately (``other_wall_s``).
    """
    import gtsam

    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    isam = gtsam.ISAM2(params)
    desc = (f"ISAM2Params(): relinearizeThreshold={relinearize_threshold}, "
            f"relinearizeSkip={relinearize_skip}, other fields default "
            f"({params.getFactorization()} factorization, "
            f"cacheLinearizedFactors={params.cacheLinearizedFactors})")

    n = stream.num_poses
    odom = [gtsam.Pose2(*z) for z in stream.odom_meas.tolist()]
    odom_factors = [
        gtsam.BetweenFactorPose2(k, k + 1, odom[k],
                                 gtsam.noiseModel.Gaussian.Information(stream.odom_info[k]))
        for k in range(n - 1)
    ]
    loop_factors = [
        gtsam.BetweenFactorPose2(int(i), int(j), gtsam.Pose2(*z),
                                 gtsam.noiseModel.Gaussian.Information(info))
        for i, j, z, info in zip(stream.loop_i, stream.loop_j, stream.loop_meas.tolist(),
                                 stream.loop_info, strict=True)
    ]
    prior = gtsam.PriorFactorPose2(0, gtsam.Pose2(0.0, 0.0, 0.0),
                                   gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA))
    wall = np.zeros(n)
    cpu = np.zeros(n)
    other = 0.0
    previous = gtsam.Pose2(0.0, 0.0, 0.0)
    for k in range(n):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if k == 0:
            graph.add(prior)
            values.insert(0, previous)
        else:
            graph.add(odom_factors[k - 1])
            values.insert(k, previous.compose(odom[k - 1]))
        for e in stream.loops_at[k]:
            graph.add(loop_factors[e])
        w0, c0 = time.perf_counter(), time.process_time()
        isam.update(graph, values)
        wall[k] = time.perf_counter() - w0
        cpu[k] = time.process_time() - c0
        w0 = time.perf_counter()
        previous = isam.calculateEstimatePose2(k)
        other += time.perf_counter() - w0
        if (k + 1) % 1000 == 0:
            _log(f"  iSAM2: {k + 1} poses, {wall[: k + 1].sum():.1f} s in updates")
    estimate = isam.calculateEstimate()
    poses = np.array([[p.x(), p.y(), p.theta()]
                      for p in (estimate.atPose2(k) for k in range(n))])
    return IsamResult(1e3 * wall, 1e3 * cpu, other, poses, desc)


# ------------------------------------------------------------------------------ report
def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def _stats_row(label: str, wall: np.ndarray, cpu: np.ndarray) -> str:
    return (f"| {label} | {len(wall)} | {wall.sum() / 1e3:.3f} | {cpu.sum() / 1e3:.3f} | "
            f"{_pct(wall, 50):.2f} | {_pct(wall, 95):.2f} | {wall.max():.2f} | "
            f"{_pct(cpu, 50):.2f} | {_pct(cpu, 95):.2f} | {cpu.max():.2f} |")


def _chi2_or_nan(graph: PoseGraph, poses: np.ndarray) -> float:
    """chi2 of ``poses`` on ``graph``; NaN when the pose count does not match."""
    return chi2(graph, poses) if poses.shape[0] == graph.num_poses else math.nan


def _rel(a: float, b: float) -> float:
    return (a - b) / b if b else math.nan


def growth_table(runs: list[OptRun], isam: IsamResult | None, every: int) -> list[str]:
    """Per-run cost at about 10 %, 25 %, 50 %, 75 % and 100 % of the stream.

    Each row: our run at that many keyframes, and iSAM2's mean update over the ``every``
    poses before it (the same new data our run absorbs).
    """
    total = runs[-1].keyframes
    wanted = sorted({max(1, round(total * f)) for f in (0.1, 0.25, 0.5, 0.75, 1.0)})
    header = ["| keyframes | edges | ours run wall [ms] | ours run CPU [ms] | iterations |"
              + (f" iSAM2 mean update over the last {every} poses, wall / CPU [ms] |"
                 if isam is not None else ""),
              "|---:|---:|---:|---:|---:|" + ("---:|" if isam is not None else "")]
    rows = []
    for target in wanted:
        run = min(runs, key=lambda r: (abs(r.keyframes - target), -r.keyframes))
        row = (f"| {run.keyframes} | {run.edges} | {run.wall_ms:.1f} | {run.cpu_ms:.1f} | "
               f"{run.iterations} |")
        if isam is not None:
            lo = max(0, run.keyframes - every)
            row += (f" {isam.update_wall_ms[lo:run.keyframes].mean():.2f} / "
                    f"{isam.update_cpu_ms[lo:run.keyframes].mean():.2f} |")
        if row not in rows:
            rows.append(row)
    return header + rows


def environment() -> list[str]:
    """Header lines: CPU, cores, load, versions, our linear solver."""
    import scipy

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh
                        if ln.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        gtsam_version = importlib.metadata.version("gtsam")
    except importlib.metadata.PackageNotFoundError:
        gtsam_version = "not installed"
    from graph_slam_backend.solver.linear_solvers import make_linear_solver

    load = os.getloadavg()
    return [
        f"- cpu: {cpu}; usable cores: {len(os.sched_getaffinity(0))}",
        f"- load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}",
        f"- python {platform.python_version()}, numpy {np.__version__}, scipy "
        f"{scipy.__version__}, gtsam {gtsam_version}",
        f"- our linear_solver='auto': {make_linear_solver('auto').name}",
    ]


def profile_run(snapshot: OptimizationSnapshot, top: int) -> str:
    """cProfile one :func:`run_optimization` of ``snapshot`` (pure: same work again)."""
    profiler = cProfile.Profile()
    profiler.enable()
    run_optimization(snapshot)
    profiler.disable()
    buffer = io.StringIO()
    stats = pstats.Stats(profiler, stream=buffer)
    stats.sort_stats("tottime").print_stats(top)
    stats.sort_stats("cumulative").print_stats(top)
    return buffer.getvalue()


def format_report(args: argparse.Namespace, env: list[str], stream: Stream,
                  ours: OursResult, isam: IsamResult | None, batch: dict[str, float],
                  profile: str | None) -> str:
    """The markdown report."""
    runs = ours.runs
    wall = np.array([r.wall_ms for r in runs])
    cpu = np.array([r.cpu_ms for r in runs])
    tail = runs[-10:]
    tail_wall = np.array([r.wall_ms for r in tail])
    tail_cpu = np.array([r.cpu_ms for r in tail])
    last = runs[-1]
    chi2_ours = _chi2_or_nan(stream.graph, ours.poses)
    lines = [
        "# Incremental: city10000 streamed" if stream.num_poses == 10000
        else f"# Incremental: {args.dataset.name} streamed ({stream.num_poses} poses)",
        "",
        "## Environment",
        "",
        *env,
        "",
        "## Setup",
        "",
        f"- file: {args.dataset.name}, {stream.num_poses} poses, "
        f"{stream.num_poses - 1} odometry edges, {stream.loop_i.shape[0]} loop closures; "
        f"{stream.num_messages} messages (odometry + closures)",
        "- ours: Backend(mode='2d', keyframe_distance=0, keyframe_angle=0, keyframe_time=0, "
        "odometry_covariance='delta', odometry_history_seconds=inf, "
        f"max_iterations={args.max_iterations}"
        + "".join(f", {k}='{v}'" for k, v in ours.kernel_settings.items())
        + f"), other parameters default; optimization every {args.every} keyframes "
        "(prepare_optimization + run_optimization + apply_optimization, warm start) "
        "and at the end if keyframes were added since",
        "- robust kernels: "
        + ("off via " + ", ".join(ours.kernel_settings) if ours.kernel_settings
           else "off (the configuration has no kernel parameter; solver default: none)"),
        f"- iSAM2: {isam.params}; prior on pose 0 sigma {PRIOR_SIGMA:g}; one update per pose"
        if isam else "- iSAM2: skipped",
        f"- batch: solver.optimize(file graph, SolverConfig()) (chordal initialization, "
        f"up to 100 iterations): {batch['status']}, {batch['iterations']} iterations, "
        f"{batch['time_s']:.2f} s",
        "",
        "## Checks",
        "",
        f"- back-end keyframes: {ours.keyframes} (expected {stream.num_poses}: "
        f"{'ok' if ours.keyframes == stream.num_poses else 'MISMATCH'})",
        f"- closures accepted {ours.closures_accepted}, rejected {ours.closures_rejected}",
        f"- back-end graph vs file: {int(ours.graph_check['edges_ours'])} / "
        f"{int(ours.graph_check['edges_file'])} edges, max |measurement diff| "
        f"{ours.graph_check['max_abs_measurement_diff']:.2e}, max relative information diff "
        f"{ours.graph_check['max_rel_information_diff']:.2e}",
        "",
        "## Times",
        "",
        "Totals in s, per-run / per-update figures in ms.",
        "",
        "| what | count | total wall | total CPU | p50 wall | p95 wall | max wall | "
        "p50 CPU | p95 CPU | max CPU |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        _stats_row(f"ours: optimization runs (every {args.every})", wall, cpu),
        _stats_row(f"ours: last {len(tail)} runs ({tail[0].keyframes}-{tail[-1].keyframes} "
                   "keyframes)", tail_wall, tail_cpu),
    ]
    if isam is not None:
        lines.append(_stats_row("iSAM2: updates (one per pose)", isam.update_wall_ms,
                                isam.update_cpu_ms))
    lines += ["", *growth_table(runs, isam, args.every)]
    solve = np.array([r.solve_ms for r in runs])
    prep = np.array([r.prepare_ms for r in runs])
    apply = np.array([r.apply_ms for r in runs])
    iters = np.array([r.iterations for r in runs])
    statuses = sorted({r.status for r in runs})
    lines += [
        "",
        f"- ours, split of the optimization wall time: prepare {prep.sum() / 1e3:.3f} s, "
        f"run_optimization {solve.sum() / 1e3:.3f} s, apply {apply.sum() / 1e3:.3f} s; "
        f"iterations per run: median {np.median(iters):.0f}, max {iters.max()}; "
        f"statuses: {', '.join(statuses)}; linear solver {last.linear_solver}",
        f"- ours, run at {last.keyframes} keyframes ({last.edges} edges): "
        f"{last.wall_ms:.1f} ms wall, {last.cpu_ms:.1f} ms CPU, {last.iterations} "
        f"iterations ({last.status}), chi2 {last.chi2_initial:.6g} -> {last.chi2_final:.6g}",
        f"- ours, ingestion (add_odometry + add_loop_closure, no optimization): "
        f"{ours.messages} messages in {ours.feed_wall_s:.3f} s wall "
        f"({ours.messages / ours.feed_wall_s:,.0f} messages/s; CPU {ours.feed_cpu_s:.3f} s)",
    ]
    if isam is not None:
        lines.append(f"- iSAM2, outside the timed updates: calculateEstimatePose2 of the "
                     f"previous pose, {isam.other_wall_s:.3f} s in total")
    lines += ["", "## Final chi2 (our residuals.chi2 on the file's graph)", "",
              "| estimate | chi2 | vs batch |", "|---|---:|---:|",
              f"| batch optimize | {batch['chi2']:.6f} | |",
              f"| ours, streamed | {chi2_ours:.6f} | {_rel(chi2_ours, batch['chi2']):+.2e} |"]
    if isam is not None:
        chi2_isam = chi2(stream.graph, isam.poses)
        lines.append(f"| iSAM2, streamed | {chi2_isam:.6f} | "
                     f"{_rel(chi2_isam, batch['chi2']):+.2e} |")
    lines += ["", "## Against the targets", ""]
    p95_tail = _pct(tail_wall, 95)
    lines.append(
        f"- p95 per run near {tail[-1].keyframes} keyframes (last {len(tail)} runs): "
        f"{p95_tail:.1f} ms wall, {_pct(tail_cpu, 95):.1f} ms CPU; target <= "
        f"{TARGET_P95_MS:.0f} ms: {'met' if p95_tail <= TARGET_P95_MS else 'NOT met'} (wall)")
    if isam is not None:
        ratio_wall = wall.sum() / isam.update_wall_ms.sum()
        ratio_cpu = cpu.sum() / isam.update_cpu_ms.sum()
        lines.append(
            f"- total optimization time ours / iSAM2: {ratio_wall:.3f} wall "
            f"({wall.sum() / 1e3:.2f} s / {isam.update_wall_ms.sum() / 1e3:.2f} s), "
            f"{ratio_cpu:.3f} CPU; target <= {TARGET_TOTAL_RATIO:g}: "
            f"{'met' if ratio_wall <= TARGET_TOTAL_RATIO else 'NOT met'} (wall)")
        lines.append(
            f"- ours (optimization + ingestion) / iSAM2 updates: "
            f"{(wall.sum() / 1e3 + ours.feed_wall_s) / (isam.update_wall_ms.sum() / 1e3):.3f}"
            " wall")
    lines.append("- load average at the end: "
                 + " ".join(f"{v:.2f}" for v in os.getloadavg()))
    if profile:
        lines += ["", f"## cProfile of run_optimization at {last.keyframes} keyframes", "",
                  "```", profile.strip(), "```"]
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", type=Path, default=DEFAULT_DATASET,
                   help="2D .g2o file (default: ../shared/datasets/city10000.g2o)")
    p.add_argument("--max-poses", type=int, default=None,
                   help="stream only the first N poses (and the edges among them)")
    p.add_argument("--every", type=int, default=100,
                   help="optimize every K keyframes (default 100)")
    p.add_argument("--max-iterations", type=int, default=10,
                   help="back-end max_iterations per optimization (default 10)")
    p.add_argument("--isam2-relinearize-threshold", type=float, default=0.1)
    p.add_argument("--isam2-relinearize-skip", type=int, default=1)
    p.add_argument("--skip-isam2", action="store_true", help="leave iSAM2 out")
    p.add_argument("--profile", action="store_true",
                   help="cProfile run_optimization on the last run's snapshot")
    p.add_argument("--profile-top", type=int, default=25)
    p.add_argument("--json", type=Path, default=None, help="also write raw numbers here")
    args = p.parse_args(argv)
    if args.every < 1 or args.max_iterations < 1:
        p.error("--every and --max-iterations must be >= 1")
    if args.max_poses is not None and args.max_poses < 2:
        p.error("--max-poses must be >= 2")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the bench and print the report."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("graph_slam_backend").setLevel(logging.WARNING)
    env = environment()
    _log(f"reading {args.dataset}")
    stream = load_stream(args.dataset, args.max_poses)
    msgs = build_messages(stream)

    _log("batch optimize")
    w0 = time.perf_counter()
    res = optimize(stream.graph, SolverConfig())
    batch = {"chi2": chi2(stream.graph, res.poses), "status": res.status,
             "iterations": res.iterations, "time_s": time.perf_counter() - w0}

    _log("streaming through the back-end")
    ours = stream_ours(stream, msgs, args.every, args.max_iterations)
    profile = None
    if args.profile and ours.last_snapshot is not None:
        profile = profile_run(ours.last_snapshot, args.profile_top)

    isam = None
    if not args.skip_isam2:
        _log("streaming through iSAM2")
        isam = stream_isam2(stream, args.isam2_relinearize_threshold,
                            args.isam2_relinearize_skip)

    report = format_report(args, env, stream, ours, isam, batch, profile)
    print(report)
    if args.json is not None:
        data = {
            "args": {k: str(v) for k, v in vars(args).items()},
            "batch": batch,
            "ours": {
                "runs": [dataclasses.asdict(r) for r in ours.runs],
                "feed_wall_s": ours.feed_wall_s, "feed_cpu_s": ours.feed_cpu_s,
                "messages": ours.messages, "keyframes": ours.keyframes,
                "chi2": _chi2_or_nan(stream.graph, ours.poses), "counters": ours.counters,
                "graph_check": ours.graph_check,
            },
            "isam2": None if isam is None else {
                "params": isam.params,
                "update_wall_ms": isam.update_wall_ms.tolist(),
                "update_cpu_ms": isam.update_cpu_ms.tolist(),
                "chi2": chi2(stream.graph, isam.poses),
            },
        }
        args.json.write_text(json.dumps(data, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
