"""Command line of ``replay`` (``python -m graph_slam_backend.replay``)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from graph_slam_backend.bags.replay.replay_params import DEFAULT_NODE_NAME, load_parameters
from graph_slam_backend.bags.replay.replay_summary import print_summary
from graph_slam_backend.solver.process_setup import prepare_solver_process

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of the command."""
    parser = argparse.ArgumentParser(
        prog="replay",
        description="Replay a bag's odometry and loop closures through the back-end offline "
        "(deterministic, no DDS) and write the node's outputs, the graph, the trajectory, a "
        "PNG and a summary.",
    )
    parser.add_argument("bag", help="rosbag2 folder or .mcap file")
    parser.add_argument("--params", metavar="YAML",
                        help="ROS 2 parameters file of the node (default: built-in defaults)")
    parser.add_argument("--node-name", metavar="NAME", default=DEFAULT_NODE_NAME,
                        help="read the parameters file as this node would: its full name "
                             "(/ns/name) or its name in the root namespace; the entries "
                             "that name it or match it by wildcard, in file order, as rcl "
                             "applies them (default %(default)s)")
    parser.add_argument("--odometry-topic", metavar="TOPIC",
                        help="override the odometry topic (default: from the parameters, "
                             "else 'odometry')")
    parser.add_argument("--loop-closure-topic", metavar="TOPIC",
                        help="override the loop closure topic (default 'loop_closure')")
    parser.add_argument("--ground-truth-topic", metavar="TOPIC",
                        help="override the ground-truth topic (default 'ground_truth')")
    parser.add_argument("--out", metavar="OUT_DIR",
                        help="output folder (default: replay_output/<bag name>)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace outputs of an earlier replay in OUT_DIR")
    parser.add_argument("--no-bag", action="store_true", help="do not write the output bag")
    parser.add_argument("--outputs", choices=("node", "optimizations"), default="node",
                        help="record the outputs when the node publishes them (default) or "
                             "only after optimizations (smaller output bag)")
    parser.add_argument("--path-on-keyframes", action="store_true",
                        help="record optimized_path and graph_markers whenever the node "
                             "publishes them, also on new keyframes (the bag grows with the "
                             "square of the duration)")
    parser.add_argument("--path-budget", type=float, default=1.0, metavar="RATIO",
                        help="record optimized_path and graph_markers after an optimization "
                             "while their bytes stay within RATIO x the input bytes read so "
                             "far (default 1; inf: after every optimization); the final "
                             "path is always recorded")
    parser.add_argument("--no-compression", action="store_true",
                        help="write the output bag's MCAP chunks uncompressed (default zstd)")
    parser.add_argument("--no-png", action="store_true", help="do not write the PNG")
    parser.add_argument("--slow-decode", action="store_true",
                        help="decode with rosbags' deserialize_cdr (reference path)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command; return the exit status (0 ok, 2 bad input)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING,
                        format="replay: %(levelname)s: %(message)s")
    logging.getLogger("graph_slam_backend.bags.replay_cli").info(prepare_solver_process())
    bag = Path(args.bag)
    out_dir = Path(args.out) if args.out else Path("replay_output") / (bag.stem or "bag")
    from rosbags.rosbag2 import ReaderError, WriterError

    from graph_slam_backend.bags.replay.replay import ReplayOptions, replay

    try:
        config, topics = load_parameters(args.params, args.node_name)
        for attr in ("odometry", "loop_closure", "ground_truth"):
            value = getattr(args, f"{attr}_topic")
            if value:
                setattr(topics, attr, value)
        result = replay(
            bag, config, topics,
            ReplayOptions(out_dir=out_dir, write_bag=not args.no_bag, write_png=not args.no_png,
                          overwrite=args.overwrite, quiet=args.quiet,
                          fast_decode=not args.slow_decode, outputs=args.outputs,
                          path_on_keyframes=args.path_on_keyframes,
                          path_budget=args.path_budget,
                          compression=None if args.no_compression else "zstd"),
            params_path=args.params,
        )
    except (OSError, ValueError, ReaderError, WriterError) as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print_summary(result.summary, out_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())

