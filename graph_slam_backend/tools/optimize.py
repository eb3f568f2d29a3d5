"""Command line: optimize a g2o or TORO file.

``optimize INPUT.g2o|INPUT.graph [-o OUTPUT.g2o|OUTPUT.graph] [--algorithm gn|lm|auto]``
``[--max-iterations N] [--json] [--robust] [--loop-kernel NAME[:WIDTH]]``
``[--odometry-kernel NAME[:WIDTH]]``,
also ``python -m graph_slam_backend.optimize`` and ``ros2 run graph_slam_backend optimize``.
A file ending in ``.graph`` is TORO (:mod:`graph_slam_backend.io.toro`: ``VERTEX2``/``EDGE2``,
``VERTEX3``/``EDGE3``), any other g2o (:mod:`graph_slam_backend.io.g2o`), for the input and
for ``-o`` alike, so ``optimize in.graph -o out.g2o`` converts as it optimizes.
A g2o file with points or priors (``VERTEX_XY``/``EDGE_SE2_XY``, ``VERTEX_TRACKXYZ``/
``EDGE_SE3_TRACKXYZ``/``PARAMS_SE3OFFSET``, ``EDGE_PRIOR_SE2``, ``EDGE_PRIOR_SE2_XY``,
``EDGE_SE3_PRIOR``, ``EDGE_SE3_XYZ_PRIOR``, GTSAM's ``LANDMARK2``;
:mod:`graph_slam_backend.io.g2o_factors`) is read as a factor graph, optimized from its
estimate (missing vertices started from the measurements) and written back as g2o; with
``--robust`` its loop closures and priors (position fixes) may be wrong
(:func:`graph_slam_backend.solver.robust_priors.optimize_robust_factors`), and the dropped
ones are left out of the output. A TORO-style file with GTSAM's ``BR`` / ``LANDMARK`` /
``VERTEX_XY`` lines (:mod:`graph_slam_backend.io.toro_landmarks`) is read and written the
same way (as ``.graph``: g2o has no bearing-range tag).
Edges between consecutive vertex ids are odometry, all others loop closures. With wrong loop
closures in the file, ``--robust`` runs
:func:`graph_slam_backend.solver.robust_pipeline.optimize_robust`
(DCS stages, then least squares over the consistent closures); see the README for measurements.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.graph.pose_graph import GraphError, PoseGraph
from graph_slam_backend.io.g2o import G2oParseError, G2oReport, write_g2o
from graph_slam_backend.io.g2o_factors import read_g2o_graph, write_factor_graph
from graph_slam_backend.io.toro import parse_toro, write_toro
from graph_slam_backend.io.toro_landmarks import (
    has_landmark_lines,
    parse_toro_landmarks,
    write_toro_landmarks,
)
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.optimizer import OptimizationResult, SolverConfig, optimize
from graph_slam_backend.solver.process_setup import prepare_solver_process
from graph_slam_backend.solver.robust_pipeline import optimize_robust
from graph_slam_backend.solver.robust_priors import optimize_robust_factors


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the command."""
    parser = argparse.ArgumentParser(
        prog="optimize", description=__doc__.splitlines()[0],
        epilog="Formats go by the file name: a name ending in .graph is TORO (VERTEX2/EDGE2, "
               "VERTEX3/EDGE3; EDGE2 information xx xy yy tt xt yt in the frame of the first "
               "pose, EDGE3 21 entries over roll pitch yaw x y z, identity when absent), any "
               "other g2o (VERTEX_SE2/EDGE_SE2, VERTEX_SE3:QUAT/EDGE_SE3:QUAT, FIX). "
               "'optimize in.graph -o out.g2o' converts TORO to g2o, and back; with "
               "--max-iterations 0 --initialization none it only converts.")
    parser.add_argument("input", help="g2o file, or TORO file (.graph), to optimize")
    parser.add_argument("-o", "--output",
                        help="write the optimized graph here: TORO when the name ends in "
                             ".graph, else g2o")
    parser.add_argument("--algorithm", choices=("auto", "gn", "lm"), default="auto",
                        help="auto: Gauss-Newton with a Levenberg-Marquardt fallback (default)")
    parser.add_argument("--max-iterations", type=int, default=100, metavar="N")
    parser.add_argument("--relative-tolerance", type=float, default=None, metavar="X",
                        help="stop when chi2 falls by less than this fraction (default 1e-9)")
    parser.add_argument("--initialization", choices=("chordal", "none"), default="chordal",
                        help="chordal (default) or none: start from the file's estimate")
    parser.add_argument("--linear-solver", choices=("auto", "scipy", "cholmod"), default="auto")
    parser.add_argument("--indefinite-information", choices=("repair", "keep", "error"),
                        default="repair",
                        help="what to do with information matrices that are not positive "
                             "definite (default: replace by the nearest positive definite)")
    parser.add_argument("--robust", action="store_true",
                        help="reject wrong loop closures (DCS stages, then a clean refit)")
    parser.add_argument("--loop-kernel", type=_kernel, default=RobustKernel(),
                        metavar="NAME[:WIDTH]",
                        help="robust kernel on loop closures: none, huber, cauchy or dcs")
    parser.add_argument("--odometry-kernel", type=_kernel, default=RobustKernel(),
                        metavar="NAME[:WIDTH]", help="robust kernel on odometry edges")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    return parser


def is_toro(path: str) -> bool:
    """Whether a file name is a TORO file (ends in ``.graph``, any case)."""
    return str(path).lower().endswith(".graph")


def _kernel(text: str) -> RobustKernel:
    """Parse ``NAME[:WIDTH]`` into a kernel (argparse type)."""
    name, _, width = text.partition(":")
    try:
        return RobustKernel(name, float(width) if width else 1.0)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def summary(graph: PoseGraph | FactorGraph, result: OptimizationResult, report: G2oReport,
            rejected: int | None = None) -> dict:
    """Return the JSON summary of a run (``rejected``: loop closures dropped by --robust).

    For a factor graph ``vertices`` counts poses and points, ``edges`` every factor, and
    ``factors`` gives the count per kind.
    """
    extra = {}
    if isinstance(graph, FactorGraph):
        extra = {"points": graph.num_points, "undetermined_points": result.undetermined_points,
                 "factors": {"pose_pose": graph.poses.num_edges,
                             "observations": graph.observations.count,
                             "bearing_ranges": graph.bearing_ranges.count,
                             "pose_priors": graph.pose_priors.count,
                             "position_priors": graph.position_priors.count}}
    poses = graph.poses if isinstance(graph, FactorGraph) else graph
    return {
        "rejected_loop_closures": rejected,
        "vertices": poses.num_poses + (graph.num_points if extra else 0),
        "edges": graph.num_factors if extra else poses.num_edges,
        "dimension": poses.dim,
        **extra,
        "iterations": result.iterations,
        "chi2_initial": result.chi2_initial,
        "chi2_final": result.chi2_final,
        "chi2_history": result.chi2_history,
        "time_s": result.time_s,
        "status": result.status,
        "message": result.message,
        "initialization": result.initialization,
        "algorithm": result.algorithm,
        "linear_solver": result.linear_solver,
        "unknown_tags": report.unknown_tags,
        "indefinite_information": report.indefinite_information,
    }


def _read(path: str, report: G2oReport, indefinite: str) -> PoseGraph | FactorGraph:
    """Read a g2o or TORO file: a factor graph when it has points, priors or landmarks."""
    if not is_toro(path):
        return read_g2o_graph(path, report, indefinite=indefinite)
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError as exc:
        raise G2oParseError(f"{path} is not a text file: {exc}") from None
    parse = parse_toro_landmarks if has_landmark_lines(text) else parse_toro
    graph, seen = parse(text, indefinite=indefinite)
    report.__dict__.update(seen.__dict__)
    return graph


def _write(graph: FactorGraph, path: str) -> None:
    """Write a factor graph: TORO-style with landmark lines, or g2o, by the file name."""
    (write_toro_landmarks if is_toro(path) else write_factor_graph)(graph, path)


def _config(args: argparse.Namespace) -> SolverConfig:
    tolerance = {} if args.relative_tolerance is None else {
        "relative_tolerance": args.relative_tolerance}
    return SolverConfig(algorithm=args.algorithm, max_iterations=args.max_iterations,
                        initialization=args.initialization, linear_solver=args.linear_solver,
                        kernels=RobustKernels(args.odometry_kernel, args.loop_kernel),
                        **tolerance)


def _solve(args: argparse.Namespace, graph: PoseGraph | FactorGraph,
           robust_solver: Callable) -> tuple[OptimizationResult, Any]:
    """Optimize; return the result and what ``--robust`` rejected (``None`` without it).

    With ``--robust`` the graph goes through ``robust_solver`` and the time is the whole
    pipeline's.
    """
    if not args.robust:
        return optimize(graph, _config(args)), None
    robust = robust_solver(graph, _config(args))
    robust.final.time_s = robust.time_s
    return robust.final, robust.rejected


def _optimize_factor_graph(args: argparse.Namespace, graph: FactorGraph,
                           report: G2oReport) -> int:
    """Optimize a graph with points, priors or landmarks, written as its format can hold."""
    toro_out = args.output and is_toro(args.output)
    if (toro_out and (graph.observations.count or graph.pose_priors.count
                      or graph.position_priors.count)) or (
            args.output and not toro_out and graph.bearing_ranges.count):
        what = ("a TORO output holds poses, landmarks and bearing-range lines only" if toro_out
                else "g2o has no tag for bearing-range observations (write a .graph file)")
        print(f"optimize: {args.input}: {what}", file=sys.stderr)
        return 2
    result, rejected = _solve(args, graph, optimize_robust_factors)
    rejected = rejected or {}
    if args.output:
        out = graph.without(rejected.get("loop_closures"), rejected.get("pose_priors"),
                            rejected.get("position_priors"))
        _write(out.with_estimate(result.poses, result.points), args.output)
    if args.json:
        info = summary(graph, result, report, len(rejected.get("loop_closures", ())))
        if args.robust:
            info["rejected_pose_priors"] = int(rejected["pose_priors"].size)
            info["rejected_position_priors"] = int(rejected["position_priors"].size)
        else:
            info["rejected_loop_closures"] = None
        print(json.dumps(info))
    else:
        _say(args, f"{graph.poses.num_poses} poses, {graph.num_points} points, "
                   f"{graph.num_factors} factors", result)
    return _exit_status(result)


def _say(args: argparse.Namespace, size: str, result: OptimizationResult) -> None:
    """Print the one-line result (without ``--json``); ``size`` says what was optimized."""
    print(f"{args.input}: {size}, {result.status} after {result.iterations} iterations "
          f"({result.algorithm}, {result.linear_solver}), chi2 {result.chi2_initial:.6g} -> "
          f"{result.chi2_final:.10g} in {result.time_s:.3f} s")


def _exit_status(result: OptimizationResult) -> int:
    """0 converged (or stopped at the iteration cap), 1 not converged."""
    return 0 if result.status in ("converged", "max_iterations") else 1


def main(argv: list[str] | None = None) -> int:
    """Run the command; return the exit status (0 converged, 1 not converged, 2 bad input)."""
    args = build_parser().parse_args(argv)
    prepare_solver_process()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    if args.max_iterations < 0:
        print("optimize: --max-iterations must be >= 0", file=sys.stderr)
        return 2
    report = G2oReport()
    try:
        graph = _read(args.input, report, args.indefinite_information)
    except (OSError, G2oParseError, GraphError) as exc:  # bad input: one line, no traceback
        print(f"optimize: {args.input}: {exc}", file=sys.stderr)
        return 2
    if isinstance(graph, FactorGraph):
        return _optimize_factor_graph(args, graph, report)
    result, rejected = _solve(args, graph, optimize_robust)
    if args.output:
        out = graph.copy()
        out.set_poses(result.poses)
        if rejected is not None:
            out.remove_edges(rejected)
        (write_toro if is_toro(args.output) else write_g2o)(out, args.output)
    if args.json:
        count = None if rejected is None else int(rejected.size)
        print(json.dumps(summary(graph, result, report, count)))
    else:
        _say(args, f"{graph.num_poses} vertices, {graph.num_edges} edges", result)
    return _exit_status(result)


if __name__ == "__main__":
    sys.exit(main())
