"""Benchmark: loop closures to any place visited before (not a test; CI never runs it).

``python bench/bench_old_closures.py [--durations 400 1200] [--rate 10] [--seed 7]
[--skip-old] [--keep DIR] [--json FILE]``

1. History storage and cost: 180 000 appends of 3D poses (1 h of 50 Hz odometry) into
   :class:`~graph_slam_backend.backend.odometry_history.OdometryHistory`, the bytes it holds
   and the per-append / per-lookup time, beside the version in ``git HEAD`` (the 120 s,
   20 000-message window) when it can be loaded.
2. For every duration: a simulated ``manhattan`` bag
(:mod:`graph_slam_backend.bags.simulated.make_bag`,
   10 Hz odometry, one graph node per second, closures recorded 0.5 s late, no wrong
   ones), replayed with the shipped ``config/backend.yaml`` (and, unless ``--skip-old``,
   with the former defaults ``odometry_history_seconds: 120``, ``odometry_history_size:
   20000``, no gap limit): the fraction of the bag's (all correct) closures that end up
   accepted, the rejections by reason, the replay's ATE, and the ATE of the batch optimum
   (``solver.optimize`` on the full graph the bag encodes, against the same ground truth).
3. A closure into a 1.2 s odometry gap on a curved path: the edge error when it is
   interpolated across (no gap limit) and the outcome with the default limit.

Prints a markdown report on stdout.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from graph_slam_backend.backend import Backend  # noqa: E402
from graph_slam_backend.backend.odometry_history import OdometryHistory  # noqa: E402
from graph_slam_backend.bags.replay.replay import ReplayOptions, load_parameters, replay  # noqa: E402
from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag  # noqa: E402
from graph_slam_backend.eval.trajectory_metrics import absolute_trajectory_error  # noqa: E402
from graph_slam_backend.geometry import group, pose_to_pose7, se2  # noqa: E402
from graph_slam_backend.params.config import BackendConfig  # noqa: E402
from graph_slam_backend.solver.optimizer import optimize  # noqa: E402

HISTORY_MODULE = "graph_slam_backend/backend/odometry_history.py"
FORMER_DEFAULTS = {"odometry_history_seconds": 120.0, "odometry_history_size": 20000,
                   "max_interpolation_gap": math.inf}


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- storage
def _head_history_class() -> type | None:
    """``OdometryHistory`` as in ``git HEAD`` (``None`` if git or the file is unavailable)."""
    try:
        source = subprocess.run(["git", "-C", str(REPO), "show", f"HEAD:{HISTORY_MODULE}"],
                                check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "odometry_history_head.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("odometry_history_head", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.OdometryHistory


def bench_history(make: type, n: int = 180_000, lookup_kwargs: dict | None = None,
                  **kwargs: object) -> dict:
    """Append ``n`` 3D poses at 50 Hz, then look up 10 000 stamps one by one."""
    h = make(7, **kwargs)
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    step = 20_000_000
    start = time.perf_counter()
    for k in range(n):
        pose[0] = k
        h.append(1_000_000_000_000 + k * step, pose)
    append_s = time.perf_counter() - start
    rng = np.random.default_rng(0)
    oldest, newest = int(h.stamps[0]), int(h.stamps[-1])
    queries = rng.integers(oldest, newest, size=10_000)
    start = time.perf_counter()
    for t in queries:
        h.lookup(int(t), **(lookup_kwargs or {}))
    lookup_s = time.perf_counter() - start
    nbytes = h._stamps.nbytes + h._poses.nbytes
    return {"messages_kept": len(h), "bytes": nbytes, "mb": nbytes / 1e6,
            "append_us": 1e6 * append_s / n, "lookup_us": 1e6 * lookup_s / queries.size}


# ----------------------------------------------------------------------------- bags
def batch_optimum_ate(made) -> float:
    """ATE RMSE (m) of the full graph the bag encodes, optimized in one batch."""
    result = optimize(made.graph)
    return absolute_trajectory_error(result.poses, made.ground_truth).rmse


def bench_bag(duration: float, rate: float, seed: int, work: Path, old: bool) -> dict:
    """Make one simulated bag, replay it (shipped and former defaults), compare ATEs."""
    graph, truth = simulate_source("manhattan", int(duration) + 1, seed)
    bag = work / f"bag_{int(duration)}"
    if bag.exists():
        shutil.rmtree(bag)
    made = write_bag(graph, bag, MakeBagConfig(rate_hz=rate, node_period_s=1.0,
                                               closure_delay_s=0.5, seed=seed), truth)
    config, topics = load_parameters(REPO / "config" / "backend.yaml")
    config = config.replace(mode="2d" if graph.dim == 2 else "3d")
    row = {"duration_s": duration, "odometry_messages": made.odometry_messages,
           "closures_in_bag": made.closure_messages}
    start = time.perf_counter()
    row["batch_ate_m"] = batch_optimum_ate(made)
    row["batch_s"] = time.perf_counter() - start
    runs = {"shipped": config}
    if old:
        runs["former_defaults"] = config.replace(**FORMER_DEFAULTS)
    for label, cfg in runs.items():
        _log(f"  replay {duration:g} s ({label}) ...")
        start = time.perf_counter()
        res = replay(bag, cfg, topics, ReplayOptions(out_dir=work / f"replay_{int(duration)}_"
                                                     f"{label}", quiet=True))
        summary = res.summary
        cl = summary["closures"]
        ate = summary["accuracy"]["ate_rmse_m"]
        row[label] = {
            "closures_accepted": cl["accepted"],
            "accepted_fraction": cl["accepted"] / max(made.closure_messages, 1),
            "rejected_by_reason": cl["rejected_by_reason"],
            "pending_at_end": cl["pending_at_end"],
            "ate_m": ate["optimized"],
            "ate_raw_odometry_m": ate["raw_odometry"],
            "ate_over_batch": ate["optimized"] / row["batch_ate_m"],
            "replay_s": time.perf_counter() - start,
        }
    return row


# ----------------------------------------------------------------------------- gap
def bench_gap() -> dict:
    """A closure inside a 1.2 s gap of 20 Hz odometry on a curve: edge error if interpolated."""
    dt_ns, sub = 50_000_000, 10
    t = np.arange(0, 60.0, 0.05 / sub)
    truth = np.stack([4.0 * np.sin(0.25 * t) + 0.1 * np.sin(1.3 * t), 4.0 * (1 - np.cos(0.25 * t)),
                      se2.wrap_angle(0.25 * t + 0.3 * np.sin(0.9 * t))], -1)
    t0 = 1_700_000_000_000_000_000
    lost = range(601, 624)  # messages 601..623: 1.2 s from message 600 to 624
    out = {}
    default_gap = BackendConfig().max_interpolation_gap
    for label, gap in (("no_gap_limit", math.inf), ("default", default_gap)):
        b = Backend(BackendConfig(mode="2d", max_interpolation_gap=gap))
        cov = np.diag([1e-4] * 3 + [2.5e-5] * 3)
        for k in range(truth.shape[0] // sub):
            if k not in lost:
                b.add_odometry(t0 + k * dt_ns, pose_to_pose7(truth[sub * k], 2), cov)
        i, j = sub * 612 + 3, sub * 1150 + 3  # the older stamp in the middle of the gap
        z = se2.between(truth[i], truth[j])
        res = b.add_loop_closure(t0 + i * dt_ns // sub, t0 + j * dt_ns // sub,
                                 pose_to_pose7(z, 2), np.diag([1e-3] * 3 + [1e-4] * 3))
        if res.accepted:
            k, l_ = res.keyframes
            kf = b.keyframe_stamps()
            true_kl = se2.between(truth[sub * int((kf[k] - t0) // dt_ns)],
                                  truth[sub * int((kf[l_] - t0) // dt_ns)])
            err = group(2).between(true_kl, b.graph.measurements[res.edge])
            out[label] = {"status": "accepted", "edge_error_m": float(np.hypot(*err[:2])),
                          "edge_error_rad": float(abs(err[2]))}
        else:
            out[label] = {"status": res.status, "reason": res.reason}
    return out


def report(results: dict) -> str:
    """Markdown report."""
    lines = ["# Loop closures to old places", "", "## History (180 000 3D messages, 50 Hz)", "",
             "| version | kept | MB | append us | lookup us |", "|---|---|---|---|---|"]
    for label, h in results["history"].items():
        lines.append(f"| {label} | {h['messages_kept']} | {h['mb']:.1f} | {h['append_us']:.2f} "
                     f"| {h['lookup_us']:.1f} |")
    lines += ["", "## Simulated bags (manhattan, 10 Hz)", "",
              "| duration | config | closures in bag | accepted | fraction | rejected | "
              "ATE m | batch ATE m | ATE / batch |", "|---|---|---|---|---|---|---|---|---|"]
    for row in results["bags"]:
        for label in ("shipped", "former_defaults"):
            if label not in row:
                continue
            r = row[label]
            lines.append(
                f"| {row['duration_s']:g} s | {label} | {row['closures_in_bag']} | "
                f"{r['closures_accepted']} | {100 * r['accepted_fraction']:.1f} % | "
                f"{r['rejected_by_reason'] or '-'} | {r['ate_m']:.4f} | {row['batch_ate_m']:.4f} "
                f"| {r['ate_over_batch']:.3f} |")
    lines += ["", "## Closure into a 1.2 s odometry gap (curved path)", "",
              f"`{json.dumps(results['gap'])}`"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[400.0, 1200.0])
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--skip-old", action="store_true", help="only the shipped config")
    parser.add_argument("--keep", metavar="DIR", help="keep bags and replays here")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    results: dict = {"history": {}}
    _log("history ...")
    results["history"]["this (unbounded)"] = bench_history(OdometryHistory)
    results["history"]["this (unbounded), gap limit 0.5 s"] = bench_history(
        OdometryHistory, lookup_kwargs={"max_gap_ns": 500_000_000})
    head = _head_history_class()
    if head is not None:
        results["history"]["git HEAD (20000 / 120 s)"] = bench_history(
            head, max_size=20000, max_age_ns=120 * 10**9)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_old_"))
    work.mkdir(parents=True, exist_ok=True)
    results["bags"] = [bench_bag(d, args.rate, args.seed, work, not args.skip_old)
                       for d in args.durations]
    results["gap"] = bench_gap()
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    print(report(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
