"""End-to-end demo (``make demo``): simulate a bag, replay it through the back-end, report.

``python -m graph_slam_backend.demo [--scenario manhattan|helix] [--duration S] [--out DIR]``

1. :mod:`graph_slam_backend.bags.simulated.make_bag` simulates a robot (2D grid walk by default)
and writes
   the bag a front-end would have recorded: 10 Hz odometry with covariances, loop closures
   between stamps next to the graph nodes, recorded 0.5 s late, and ground truth.
2. :mod:`graph_slam_backend.bags.replay.replay` feeds it through the back-end with the node's
parameters
   (``config/backend.yaml``: keyframes every 0.5 m / 0.35 rad, so keyframes are *not* the
   simulated nodes and every closure is re-anchored through the odometry history, which
   keeps the whole run, so closures to any place visited before are re-anchored).
3. The summary is printed: keyframes, closures, ATE of the raw odometry and of the
   optimized trajectory, and where the PNG and the output bag are.

Everything goes to ``./demo_output/`` (replaced on every run).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from pathlib import Path

from graph_slam_backend.solver.process_setup import prepare_solver_process

__all__ = ["main", "run_demo"]

REPO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "backend.yaml"


def _parameters_file() -> Path | None:
    """Find the node's parameters file: the repository's, else the installed package share's."""
    if REPO_CONFIG.is_file():
        return REPO_CONFIG
    try:
        from ament_index_python.packages import get_package_share_directory

        path = Path(get_package_share_directory("graph_slam_backend")) / "config" / "backend.yaml"
        return path if path.is_file() else None
    except Exception:  # no ament index: use the built-in defaults
        return None


def run_demo(out: Path, scenario: str = "manhattan", duration_s: float = 400.0,
             wrong_closure_fraction: float = 0.0, seed: int = 7) -> dict:
    """Run the demo into ``out`` and return the replay summary."""
    from graph_slam_backend.bags.replay.replay import ReplayOptions, load_parameters, replay
    from graph_slam_backend.bags.simulated.make_bag import MakeBagConfig, simulate_source, write_bag
    from graph_slam_backend.params.parameters_file import parameters_yaml

    out.mkdir(parents=True, exist_ok=True)
    for name in ("bag", "replay", "params.yaml"):
        target = out / name
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    graph, truth = simulate_source(scenario, int(duration_s) + 1, seed)
    made = write_bag(graph, out / "bag", MakeBagConfig(
        rate_hz=10.0, node_period_s=1.0, closure_delay_s=0.5,
        wrong_closure_fraction=wrong_closure_fraction, seed=seed), truth,
        source=f"demo:{scenario}")
    config, topics = load_parameters(_parameters_file())
    config = config.replace(mode="2d" if graph.dim == 2 else "3d")
    params = out / "params.yaml"
    params.write_text(parameters_yaml(config))
    result = replay(made.path, config, topics, ReplayOptions(out_dir=out / "replay", quiet=False),
                    params_path=params)
    return result.summary


def main(argv: list[str] | None = None) -> int:
    """Run the demo and print its summary."""
    parser = argparse.ArgumentParser(prog="demo", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", choices=("manhattan", "helix"), default="manhattan")
    parser.add_argument("--duration", type=float, default=400.0, metavar="S",
                        help="simulated time (s), one graph node per second (default 400)")
    parser.add_argument("--wrong-closure-fraction", type=float, default=0.0, metavar="F")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", default="demo_output", metavar="DIR")
    args = parser.parse_args(argv)
    # rejections are counted in the summary; do not print one warning per message
    logging.basicConfig(level=logging.ERROR, format="demo: %(levelname)s: %(message)s")
    logging.getLogger(__name__).info(prepare_solver_process())
    out = Path(args.out)
    start = time.perf_counter()
    summary = run_demo(out, args.scenario, args.duration, args.wrong_closure_fraction, args.seed)
    cl = summary["closures"]
    ate = (summary.get("accuracy") or {}).get("ate_rmse_m", {})
    replay_dir = out / "replay"
    lines = [
        f"demo: {args.scenario}, {args.duration:g} s simulated "
        f"({summary['messages_read'].get('odometry', 0)} odometry messages)",
        f"  keyframes:      {summary['keyframes']}",
        f"  loop closures:  {cl['accepted']} accepted, {cl['rejected']} rejected"
        + (f" {cl['rejected_by_reason']}" if cl["rejected_by_reason"] else ""),
        f"  optimizations:  {summary['optimization']['runs']}, final chi2 "
        f"{summary['final']['chi2_final']:.4g}" if summary["final"] else "  optimizations: 0",
    ]
    if ate:
        lines.append(f"  ATE RMSE:       raw odometry {ate['raw_odometry']:.3f} m -> optimized "
                     f"{ate['optimized']:.3f} m")
    lines += [
        f"  plot:           {replay_dir / 'trajectory.png'}",
        f"  output bag:     {replay_dir / 'output_bag'}",
        f"  summary:        {replay_dir / 'summary.json'}",
        f"  input bag:      {out / 'bag'} (params {out / 'params.yaml'})",
        f"  took {time.perf_counter() - start:.1f} s",
    ]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
