"""What one child process of ``bench_scale.py`` measures: one solver on one generated graph.

Each role runs alone in a fresh interpreter (``bench_scale.py --child ROLE``), so its peak
RSS (``VmHWM``, read when the measured work ends and before any evaluation) is its own.
Inputs: the generated graph as a ``.g2o`` file (odometry edges ``k -> k+1`` first) and an
``.npz`` with the ground truth and the true-closure mask (one entry per edge of the file).
Output: a JSON-able dict.

* ``ours-stream``: our Backend fed vertex by vertex (``incremental_feeds.OursFeed``), a
  tick every ``every`` keyframes, then the final refinement; then, untimed, the written
  graph (``write_g2o(backend.graph)`` read back) scored against its batch optimum.
* ``isam2-stream``: GTSAM iSAM2 at the same cadence (``incremental_feeds.Isam2Feed``).
* ``ours-batch``, ``g2o-gn``, ``gtsam-gn``: one batch solve of the file from its odometry
  estimate (``peers.py``), same iteration cap and relative tolerance.

Benchmark harness only: nothing in the package or the tests imports it.
"""

from __future__ import annotations

import cProfile
import dataclasses
import io
import math
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from incremental_feeds import Isam2Feed, OursFeed, build_messages, load_stream, tick_boundaries
from tqdm import tqdm

from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.io.g2o import read_g2o, write_g2o
from graph_slam_backend.solver.kernel_dispatch import kernel_status
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2

ROLES = ("ours-stream", "isam2-stream", "ours-batch", "g2o-gn", "gtsam-gn")
#: The batch optimum of the written graph: tight tolerance, enough iterations.
OPTIMUM_TOLERANCE = 1e-12
OPTIMUM_MAX_ITERATIONS = 200


def _status_mb(field: str) -> float:
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def rss_mb() -> float:
    """Resident set size now (MB, ``/proc/self/status`` VmRSS)."""
    return _status_mb("VmRSS")


def peak_rss_mb() -> float:
    """Peak resident set size of this process image so far (MB, ``VmHWM``).

    Not ``getrusage(...).ru_maxrss``: Linux carries the parent's high-water mark at the
    fork into the child across ``exec``, so a child's ``ru_maxrss`` (and the parent's
    ``RUSAGE_CHILDREN``) is at least the parent's RSS when it spawned the child.
    """
    return _status_mb("VmHWM")


def _ate(poses: np.ndarray, truth: np.ndarray) -> float:
    if poses.shape != truth.shape:
        return math.nan
    return float(absolute_trajectory_error(poses, truth).translation.rmse)


def _pair_keys(graph: PoseGraph, edges: np.ndarray, n: int) -> np.ndarray:
    i, j = graph.edge_i[edges].astype(np.int64), graph.edge_j[edges].astype(np.int64)
    return np.minimum(i, j) * n + np.maximum(i, j)


def _progress(total: int, desc: str) -> tqdm:
    return tqdm(total=total, desc=desc, unit="kf", file=sys.stderr, mininterval=2.0,
                leave=False)


# ------------------------------------------------------------------------------ streams
def run_ours_stream(graph_path: Path, truth_path: Path, every: int,
                    overrides: dict[str, object], profile: int = 0) -> dict[str, object]:
    """Stream the file through our Backend; score the written graph afterwards (untimed).

    ``profile`` > 0: cProfile every tick (not the ingestion; the ticks' times then include
    the profiler's overhead) and keep the top ``profile`` functions by own and by
    cumulative time.
    """
    rss_start = rss_mb()
    stream = load_stream(graph_path, None)
    msgs = build_messages(stream)
    feed = OursFeed(stream, msgs, overrides)
    kernels = kernel_status()  # which kernels run (the compiled loops when built)
    rss_setup = rss_mb()
    ticks = []
    profiler = cProfile.Profile() if profile else None
    with _progress(stream.num_poses, "ours") as bar:
        for k in tick_boundaries(stream.num_poses, every):
            feed.feed(k)
            if profiler:
                profiler.enable()
            ticks.append(feed.tick())
            if profiler:
                profiler.disable()
            bar.update(k - bar.n)
    refinement, how = feed.refine()
    peak = peak_rss_mb()
    out: dict[str, object] = {
        "settings": {k: str(v) for k, v in feed.settings.items()}, "kernels": kernels,
        "ticks": [dataclasses.asdict(t) for t in ticks],
        "refinement": dataclasses.asdict(refinement), "refinement_how": how,
        "feed_wall_s": feed.feed_wall_s, "feed_cpu_s": feed.feed_cpu_s,
        "rss_start_mb": rss_start, "rss_setup_mb": rss_setup, "peak_rss_mb": peak,
    }
    backend = feed.backend
    truth = np.load(truth_path)
    poses = feed.poses()
    out["counters"] = {k: v for k, v in backend.counters.items() if v}
    out["closures"] = kept_closures(stream.graph, backend.graph, truth["true_closures"])
    out["final_chi2_file_graph"] = chi2(stream.graph, poses)
    out["ate_m"] = _ate(poses, truth["ground_truth"])
    out["written"] = score_written(backend.graph)
    if profiler:
        out["profile"] = {key: _top(profiler, key, profile) for key in ("tottime", "cumulative")}
    return out


def _top(profiler: cProfile.Profile, key: str, count: int) -> str:
    buffer = io.StringIO()
    pstats.Stats(profiler, stream=buffer).sort_stats(key).print_stats(count)
    text = buffer.getvalue()
    return text[text.find("   ncalls"):].rstrip()


def kept_closures(file_graph: PoseGraph, ours: PoseGraph, true_mask: np.ndarray
                  ) -> dict[str, int]:
    """True closures of the file whose pose pair is a loop closure in our graph."""
    n = file_graph.num_poses
    true_keys = _pair_keys(file_graph, np.flatnonzero(true_mask), n)
    ours_keys = _pair_keys(ours, np.flatnonzero(ours.edge_kind == EdgeKind.LOOP_CLOSURE), n)
    return {"true": int(true_keys.size), "true_kept": int(np.isin(true_keys, ours_keys).sum()),
            "ours_loop_edges": int(ours_keys.size)}


def score_written(graph: PoseGraph) -> dict[str, object]:
    """The written graph's estimate against the batch optimum of that graph.

    The graph is written with ``write_g2o`` (as ``replay`` writes ``graph.g2o``) and read
    back.  Its optimum: ``optimize`` with ``relative_tolerance`` 1e-12 from a chordal start
    (every pose at the identity first, so the chordal estimate is the one taken), and once
    more warm from the written estimate; the lower is the batch optimum.
    """
    with tempfile.TemporaryDirectory(prefix="bench_scale_written_") as tmp:
        path = Path(tmp) / "graph.g2o"
        write_g2o(graph, path)
        written = read_g2o(path)
    value = chi2(written)
    start = written.copy()
    start.set_poses(group(written.dim).identity((written.num_poses,)))
    runs = {}
    for name, g, init in (("chordal", start, "chordal"), ("warm", written, "none")):
        w0 = time.perf_counter()
        res = optimize(g, SolverConfig(initialization=init, consistent_chi2_per_residual=0.0,
                                       relative_tolerance=OPTIMUM_TOLERANCE,
                                       max_iterations=OPTIMUM_MAX_ITERATIONS))
        runs[name] = {"chi2": chi2(written, res.poses), "iterations": res.iterations,
                      "status": str(res.status), "time_s": time.perf_counter() - w0}
    best = min(runs, key=lambda k: runs[k]["chi2"])
    optimum = runs[best]["chi2"]
    return {"edges": written.num_edges, "chi2": value, "optimum": optimum, "optimum_from": best,
            "rel": (value - optimum) / optimum if optimum else math.nan, "runs": runs,
            "dof": written.num_edges * written.tangent_size
            - (written.num_poses - 1) * written.tangent_size}


def run_isam2_stream(graph_path: Path, truth_path: Path, every: int) -> dict[str, object]:
    """Stream the file through GTSAM iSAM2 at the same cadence."""
    rss_start = rss_mb()  # gtsam is loaded (bench_scale.load_blas_users)
    stream = load_stream(graph_path, None)
    isam = Isam2Feed(stream)
    rss_setup = rss_mb()
    ticks = []
    with _progress(stream.num_poses, "iSAM2") as bar:
        for k in tick_boundaries(stream.num_poses, every):
            ticks.append(isam.tick(k))
            bar.update(k - bar.n)
    peak = peak_rss_mb()
    truth = np.load(truth_path)
    poses = isam.poses()
    return {"params": isam.params, "ticks": [dataclasses.asdict(t) for t in ticks],
            "rss_start_mb": rss_start, "rss_setup_mb": rss_setup, "peak_rss_mb": peak,
            "final_chi2_file_graph": chi2(stream.graph, poses),
            "ate_m": _ate(poses, truth["ground_truth"])}


# ------------------------------------------------------------------------------ batch
def run_batch(role: str, graph_path: Path, truth_path: Path, max_iterations: int,
              rel_tol: float) -> dict[str, object]:
    """One batch solve of the file from its odometry estimate: ours, g2o GN or GTSAM GN."""
    from peers import PEERS

    if role == "g2o-gn":
        import g2opy  # noqa: F401  (loaded before the baseline RSS)
    rss_start = rss_mb()
    graph = read_g2o(graph_path)
    kernel_status()  # ours: the kernels loaded before the timing (no effect on the peers)
    if role == "ours-batch":
        w0 = time.perf_counter()
        res = optimize(graph, SolverConfig(relative_tolerance=rel_tol,
                                           max_iterations=max_iterations))
        seconds = time.perf_counter() - w0
        poses, iterations, status = res.poses, res.iterations, str(res.status)
        detail = "optimize(SolverConfig(relative_tolerance, max_iterations)), chordal start"
    else:
        peer = PEERS[role](graph_path, max_iterations, rel_tol)
        seconds, iterations, status, detail = peer.time_s, peer.iterations, peer.status, peer.detail
        poses = peer.poses
    peak = peak_rss_mb()
    truth = np.load(truth_path)
    return {"time_s": seconds, "iterations": int(iterations), "status": status,
            "detail": detail, "chi2": chi2(graph, poses), "chi2_initial": chi2(graph),
            "ate_m": _ate(poses, truth["ground_truth"]), "rss_start_mb": rss_start,
            "peak_rss_mb": peak}


def run_role(role: str, graph_path: Path, truth_path: Path, every: int,
             overrides: dict[str, object], max_iterations: int, rel_tol: float,
             profile: int = 0) -> dict[str, object]:
    """Dispatch one child role (see the module docstring)."""
    if role == "ours-stream":
        return run_ours_stream(graph_path, truth_path, every, overrides, profile)
    if role == "isam2-stream":
        return run_isam2_stream(graph_path, truth_path, every)
    if role in ROLES:
        return run_batch(role, graph_path, truth_path, max_iterations, rel_tol)
    raise ValueError(f"unknown role {role!r}")
