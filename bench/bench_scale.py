"""Benchmark: 10k / 30k / 100k-keyframe drives streamed through our back-end beside iSAM2.

Not a test; CI never runs it.  From the repository root::

    nice -n 10 .venv/bin/python bench/bench_scale.py --sizes 10000 --json /tmp/scale.json
    nice -n 10 .venv/bin/python bench/bench_scale.py --quick              # 2,000 keyframes
    nice -n 10 .venv/bin/python bench/bench_scale.py --kinds city_walk --sizes 30000 \\
        --seeds 0 1 2

Per kind (``city_walk`` 2D, ``multilevel_drive`` 3D:
:mod:`graph_slam_backend.eval.scale_drives`), size and seed, the drive is generated once
and written as a ``.g2o`` file; then each solver runs in its own child process (this script
with ``--child ROLE``, ``bench/scale_runs.py``), one after the other, so that each peak RSS
is its own:

1. **ours**: the Backend fed vertex by vertex (every message a keyframe, robust kernels
   off, odometry guards off: ``incremental_feeds.backend_config``), a tick
   (``prepare_optimization`` + ``run_optimization`` + ``apply_optimization``) every
   ``--every`` keyframes and at the end, then the final refinement (a full run);
2. **iSAM2**: ``gtsam.ISAM2`` fed the same vertices and every factor at the same cadence,
   one ``update`` + ``calculateEstimate`` per tick;
3. **batch** from the file's odometry estimate: ours (``optimize``, chordal start), g2o GN
   and GTSAM GN (``bench/peers.py``), same ``--max-iterations`` and ``--rel-tol``.

Then, untimed, our written graph (``write_g2o(backend.graph)`` read back) is scored
against its own batch optimum, and the true closures it kept are counted.  Markdown on
stdout, progress on stderr, ``--json`` the raw numbers.  Times are reported, never judged.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

BLAS_AT_START = limit_blas_threads(1)  # before numpy loads: the variables still count

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from incremental_feeds import override_argument  # noqa: E402
from scale_report import format_report  # noqa: E402

from graph_slam_backend.eval.scale_drives import (  # noqa: E402
    SCALE_DRIVE_KINDS,
    ScaleDriveConfig,
    simulate_scale_drive,
)
from graph_slam_backend.io.g2o import write_g2o  # noqa: E402
from graph_slam_backend.solver.residuals import chi2  # noqa: E402

DEFAULT_SIZES = (10_000, 30_000, 100_000)
QUICK_SIZES = (2_000,)
STREAM_ROLES = ("ours-stream", "isam2-stream")
BATCH_ROLES = ("ours-batch", "g2o-gn", "gtsam-gn")


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def generate(kind: str, size: int, seed: int, folder: Path) -> dict[str, object]:
    """Generate one drive, write ``graph.g2o`` and ``truth.npz`` into ``folder``; describe it."""
    w0 = time.perf_counter()
    drive = simulate_scale_drive(ScaleDriveConfig(kind=kind, num_poses=size, seed=seed))
    seconds = time.perf_counter() - w0
    g = drive.graph
    write_g2o(g, folder / "graph.g2o")
    np.savez(folder / "truth.npz", ground_truth=drive.ground_truth,
             true_closures=drive.true_closures)
    d = g.tangent_size
    return {"kind": kind, "size": size, "seed": seed, "dim": g.dim, "poses": g.num_poses,
            "edges": g.num_edges, "closures": int(drive.true_closures.sum()),
            "block_side_m": drive.block_side_m, "node_period_s": drive.node_period_s,
            "generate_s": seconds, "chi2_truth": chi2(g, drive.ground_truth),
            "chi2_truth_dof": g.num_edges * d, "dof": (g.num_edges - g.num_poses + 1) * d,
            "chi2_odometry_start": chi2(g)}


def run_child(role: str, folder: Path, args: argparse.Namespace) -> dict[str, object]:
    """Run one role in a fresh interpreter; its JSON result, or ``{"error": ...}``."""
    out = folder / f"{role}.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", role,
           "--graph", str(folder / "graph.g2o"), "--truth", str(folder / "truth.npz"),
           "--out", str(out), "--every", str(args.every),
           "--max-iterations", str(args.max_iterations), "--rel-tol", str(args.rel_tol),
           "--profile", str(args.profile)]
    for name, value in args.set:
        cmd += ["--set", f"{name}={value}"]
    w0 = time.perf_counter()
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, check=False)
    wall = time.perf_counter() - w0
    if done.returncode != 0 or not out.is_file():
        return {"error": f"exit status {done.returncode}", "process_s": wall}
    result = json.loads(out.read_text())
    result["process_s"] = wall
    return result


def run_stream(kind: str, size: int, seed: int, args: argparse.Namespace) -> dict[str, object]:
    """Generate one drive and run every role on it."""
    with tempfile.TemporaryDirectory(prefix=f"bench_scale_{kind}_{size}_{seed}_") as tmp:
        folder = Path(tmp)
        _log(f"{kind} {size} seed {seed}: generating")
        run: dict[str, object] = {"graph": generate(kind, size, seed, folder), "roles": {}}
        g = run["graph"]
        _log(f"  {g['poses']} poses, {g['edges']} edges, {g['closures']} closures, "
             f"{g['generate_s']:.2f} s")
        roles = [r for r in STREAM_ROLES if r != "isam2-stream" or not args.skip_isam2]
        roles += [] if args.skip_batch else list(BATCH_ROLES)
        for role in roles:
            _log(f"  {role} ...")
            result = run_child(role, folder, args)
            run["roles"][role] = result
            _log(f"  {role}: " + (result["error"] if "error" in result
                                  else f"{result['process_s']:.1f} s process"))
    return run


def environment() -> list[str]:
    """Header lines (``bench_incremental.environment``, every BLAS user loaded) and niceness."""
    from bench_incremental import environment as incremental_environment

    blas_now = load_blas_users(gtsam=True)
    return [*incremental_environment(blas_now), f"- niceness {os.nice(0)}"]


def load_blas_users(gtsam: bool) -> str:
    """Load scipy's sparse solvers, CHOLMOD (when installed) and gtsam; cap BLAS again.

    Also start loading our compiled kernels in the background, as the node and ``replay``
    do at start-up (``solver.process_setup.prepare_solver_process``).
    """
    import scipy.sparse.linalg  # noqa: F401

    from graph_slam_backend.solver.linear_solvers import make_linear_solver
    from graph_slam_backend.solver.process_setup import prepare_solver_process

    make_linear_solver("auto")
    if gtsam:
        import gtsam  # noqa: F401
    return prepare_solver_process()


# ------------------------------------------------------------------------------ main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kinds", nargs="+", choices=sorted(SCALE_DRIVE_KINDS),
                   default=sorted(SCALE_DRIVE_KINDS))
    p.add_argument("--sizes", nargs="+", type=int, default=None,
                   help="keyframes per drive (default 10000 30000 100000)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--every", type=int, default=100, help="keyframes per tick (100)")
    p.add_argument("--quick", action="store_true",
                   help="a smoke run: 2,000 keyframes, seed 0 (unless --sizes / --seeds)")
    p.add_argument("--set", action="append", default=[], type=override_argument,
                   metavar="NAME=VALUE", help="override a BackendConfig field (repeatable)")
    p.add_argument("--max-iterations", type=int, default=100, help="batch solvers' cap")
    p.add_argument("--rel-tol", type=float, default=1e-6, help="batch solvers' tolerance")
    p.add_argument("--skip-isam2", action="store_true", help="no iSAM2 stream")
    p.add_argument("--skip-batch", action="store_true", help="no batch solves")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="cProfile our ticks and print the top N functions (times then "
                        "include the profiler's overhead)")
    p.add_argument("--json", type=Path, default=None, help="also write raw numbers here")
    # a child process: one role on one generated graph (internal)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--graph", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--truth", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.sizes is None:
        args.sizes = list(QUICK_SIZES if args.quick else DEFAULT_SIZES)
    if args.every < 1 or min(args.sizes) < 2:
        p.error("--every must be >= 1 and every size >= 2")
    return args


def child_main(args: argparse.Namespace) -> int:
    """One role (``--child``): run it and write its JSON."""
    from scale_runs import run_role

    load_blas_users(gtsam=args.child in ("isam2-stream", "gtsam-gn"))  # ours: no gtsam
    result = run_role(args.child, args.graph, args.truth, args.every, dict(args.set),
                      args.max_iterations, args.rel_tol, args.profile)
    args.out.write_text(json.dumps(result, default=str) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the bench and print the report."""
    args = parse_args(argv)
    if args.child:
        return child_main(args)
    env = environment()
    runs = [run_stream(kind, size, seed, args)
            for kind in args.kinds for size in args.sizes for seed in args.seeds]
    env.append("- load average at the end: " + " ".join(f"{v:.2f}" for v in os.getloadavg()))
    print(format_report(args, env, runs))
    if args.json is not None:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                         "environment": env, "runs": runs},
                                        indent=1, default=str) + "\n")
        _log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
