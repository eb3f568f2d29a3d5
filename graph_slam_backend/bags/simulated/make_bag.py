"""Write a rosbag2 (MCAP) bag as a SLAM front-end would have recorded it, from a pose graph.

``make_bag --from-g2o FILE | --simulate manhattan|helix|corridor|outdoor|garage
[--rate HZ] [--duration S] [--closure-delay S] [--wrong-closure-fraction F]
[--odometry-covariance delta|absolute] [--seed N] -o OUT``, also
``python -m graph_slam_backend.make_bag`` and ``ros2 run graph_slam_backend make_bag``.

What the bag holds
------------------
The source is a pose graph (a g2o file or a simulated graph with ground truth), first
brought into *bag form* (:func:`bag_form`): its odometry chain is the consecutive edges
``k -> k+1`` and every other edge is a loop closure from the older to the newer node (an
edge stored newer -> older is inverted: ``Z' = Z^-1``, ``Cov' = Ad(Z) Cov Ad(Z)^T``, the
first-order equivalent).  That graph, :attr:`MakeBagResult.graph`, is what the bag encodes:
replayed with :meth:`MakeBagResult.backend_parameters` (every node a keyframe) the back-end
rebuilds exactly that graph.

* Node ``k`` is at stamp ``t_k = start + k * node_period``.
* ``odometry`` (``geometry_msgs/PoseWithCovarianceStamped``, ``frame_id`` = odom frame, the
  pose of the base frame): ``O_0`` = node 0's pose, ``O_{k+1} = O_k * Z_{k,k+1}`` (the
  composition of the consecutive edges), and ``m = round(rate * node_period)`` messages per
  node interval at ``t_k + floor(j * node_period / m)``, ``j = 0..m-1`` (plus the last node).
  Between nodes the pose is interpolated as the back-end's odometry history does: linear
  translation in the odom frame, yaw the shorter way (2D) or slerp (3D), with
  ``s = j / m``.  Exact at node stamps.
* Covariance ``--odometry-covariance delta`` (default): each message carries the covariance
  of the motion since the previous message (body frame).  The shares are chosen so that the
  back-end's compounding ``Ad(D^-1) [sum_j Ad(D_j) C_j Ad(D_j)^T] Ad(D^-1)^T`` gives back
  the edge covariance ``C`` exactly: ``C_j = Ad(D_j^-1) (S / m) Ad(D_j^-1)^T`` with
  ``S = Ad(Z) C Ad(Z)^T`` and ``D_j`` the motion since the interval's node.
  ``absolute``: each message carries the covariance of the accumulated pose along the odom
  axes, grown by the same recursion ``Cov_{k+1} = Ad(Z^-1) Cov_k Ad(Z^-1)^T + C_k`` at the
  nodes (so the back-end's derived relative covariance is ``C_k``).  Edge covariances are
  the inverse of the graph's information, converted to the ROS parameterization by
  :mod:`graph_slam_backend.noise.information`.
* ``loop_closure`` (``PoseWithCovarianceStamped``): ``header.stamp = t_j``, ``header.frame_id
  = t_i`` as ``"<sec>.<nine decimals>"``, the pose of the robot at ``t_j`` in the robot
  frame at ``t_i``, covariance along the axes of that frame.  ``t_i``/``t_j`` are odometry
  message stamps *next to* the nodes (never a node stamp when ``m >= 3``), nearer to their
  node than to any other; the measurement is re-expressed there through the recorded
  odometry so the back-end's re-anchoring gives back the graph edge.  Each closure is
  recorded ``--closure-delay`` seconds after ``t_j``.
* ``ground_truth`` (simulated, or ``--ground-truth FILE.g2o``): the true node poses at the
  node stamps, a ``geometry_msgs/PoseStamped`` stream (``--ground-truth-format poses``) or
  one ``nav_msgs/Path`` at the end (``path``).

The simulator (``--simulate``) is :func:`graph_slam_backend.eval.simulation.simulate`
(``manhattan``, ``helix``) or :func:`graph_slam_backend.eval.long_loops.simulate_long_loops`
(``corridor``, ``outdoor``, ``garage``: long loops at 1.5-2 m/s, drift between closures): odometry
and closure noise are drawn from the covariance whose inverse is the edge information, i.e.
the covariance written in the bag (per interval).  ``--wrong-closure-fraction`` replaces that
fraction of the closures by wrong ones (1.5-4 m and up to 90 degrees off), as a front-end
with perceptual aliasing would produce; they stay in :attr:`MakeBagResult.graph`.

Code
----
:mod:`~graph_slam_backend.bags.simulated.bag_form` (bag form, edge covariances, wrong closures),
:mod:`~graph_slam_backend.bags.simulated.bag_messages` (odometry timeline, covariances, closure
placement), :mod:`~graph_slam_backend.bags.simulated.make_bag_config` (:class:`MakeBagConfig`),
:mod:`~graph_slam_backend.bags.simulated.bag_from_graph` (:func:`write_bag`,
:class:`MakeBagResult`);
this module is the command and re-exports those names.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import numpy as np

from graph_slam_backend.bags.simulated.bag_form import bag_form, corrupt_closures, edge_covariances
from graph_slam_backend.bags.simulated.bag_from_graph import MakeBagResult, write_bag
from graph_slam_backend.bags.simulated.make_bag_config import NS, MakeBagConfig
from graph_slam_backend.graph.pose_graph import PoseGraph

SIMULATIONS = ("manhattan", "helix", "corridor", "outdoor", "garage")
"""The scenarios of ``--simulate``."""

__all__ = [
    "MakeBagConfig",
    "MakeBagResult",
    "bag_form",
    "corrupt_closures",
    "edge_covariances",
    "main",
    "simulate_source",
    "write_bag",
]


def simulate_source(
    scenario: str, num_poses: int, seed: int = 0, node_period_s: float = 1.0
) -> tuple[PoseGraph, np.ndarray]:
    """Simulate a graph and its ground truth.

    Parameters
    ----------
    scenario
        ``'manhattan'`` (2D) or ``'helix'`` (3D), see :mod:`graph_slam_backend.eval.simulation`;
        or a long-loop kind, ``'corridor'``, ``'outdoor'`` (2D) or ``'garage'`` (3D), see
        :mod:`graph_slam_backend.eval.long_loops`, driven at its speed with a node every
        ``node_period_s``.
    num_poses
        Number of poses.
    seed
        Random seed of the simulation.
    node_period_s
        Time between nodes (s); only the long-loop kinds depend on it.

    Returns
    -------
    graph : PoseGraph
        The noisy graph.
    ground_truth : numpy.ndarray
        ``(N, 3|7)`` true poses.
    """
    from graph_slam_backend.eval.long_loops import (
        LONG_LOOP_KINDS,
        LongLoopConfig,
        simulate_long_loops,
    )
    from graph_slam_backend.eval.simulation import SimulationConfig, simulate

    if scenario in LONG_LOOP_KINDS:
        sim = simulate_long_loops(LongLoopConfig(
            kind=scenario, duration_s=(int(num_poses) - 1) * node_period_s,
            node_period_s=node_period_s, seed=seed))
    else:
        sim = simulate(SimulationConfig(scenario=scenario, num_poses=int(num_poses), seed=seed))
    return sim.graph, sim.ground_truth


# ------------------------------------------------------------------------------ CLI
def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of the command."""
    parser = argparse.ArgumentParser(
        prog="make_bag",
        description="Write a rosbag2 (MCAP) bag of odometry and loop closures from a pose "
        "graph (g2o file or simulation), as a front-end would have recorded it.",
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-g2o", metavar="FILE", help="source pose graph (g2o)")
    src.add_argument("--simulate", choices=SIMULATIONS,
                     help="simulate a 2D grid walk, a 3D helix, or a long-loop drive: a 2D "
                          "corridor loop, a 2D outdoor loop, a 3D multi-level garage (with "
                          "ground truth)")
    parser.add_argument("-o", "--output", required=True, metavar="OUT",
                        help="bag folder to create (must not exist)")
    parser.add_argument("--rate", type=float, default=10.0, metavar="HZ",
                        help="odometry rate (default 10 Hz)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="bag duration: g2o input spreads its nodes over it; simulation "
                             "makes duration/node-period + 1 poses (default 300 s)")
    parser.add_argument("--node-period", type=float, metavar="S",
                        help="time between graph nodes (default 1 s, or duration/(N-1))")
    parser.add_argument("--closure-delay", type=float, default=0.5, metavar="S",
                        help="loop closures are recorded this long after their newer stamp")
    parser.add_argument("--wrong-closure-fraction", type=float, default=0.0, metavar="F",
                        help="fraction of loop closures made wrong (outliers)")
    parser.add_argument("--odometry-covariance", choices=("delta", "absolute"), default="delta")
    parser.add_argument("--seed", type=int, default=0, metavar="N")
    parser.add_argument("--start-time", type=float, default=1000.0, metavar="S",
                        help="stamp of the first node (s)")
    parser.add_argument("--ground-truth", metavar="FILE",
                        help="g2o file with the true poses of --from-g2o's nodes")
    parser.add_argument("--ground-truth-format", choices=("poses", "path"), default="poses",
                        help="ground truth as a PoseStamped stream or one nav_msgs/Path")
    parser.add_argument("--write-params", metavar="YAML",
                        help="also write back-end parameters that rebuild the graph exactly "
                             "(every node a keyframe)")
    parser.add_argument("--write-graph", metavar="G2O",
                        help="also write the graph the bag encodes (closures older->newer)")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command; return the exit status (0 ok, 2 bad input)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING,
                        format="make_bag: %(message)s")
    try:
        truth = None
        if args.from_g2o:
            from graph_slam_backend.io.g2o import read_g2o

            graph = read_g2o(args.from_g2o)
            source = f"g2o:{Path(args.from_g2o).name}"
            if args.ground_truth:
                gt_graph = read_g2o(args.ground_truth)
                if gt_graph.num_poses != graph.num_poses or gt_graph.dim != graph.dim:
                    raise ValueError("--ground-truth does not have the same nodes")
                truth = gt_graph.poses.copy()
        else:
            period = args.node_period or 1.0
            duration = args.duration or 300.0
            num = int(math.floor(duration / period + 1e-9)) + 1
            graph, truth = simulate_source(args.simulate, num, args.seed, period)
            source = f"simulate:{args.simulate}"
        config = MakeBagConfig(
            rate_hz=args.rate,
            node_period_s=args.node_period if args.simulate is None else (
                args.node_period or 1.0),
            duration_s=args.duration if args.simulate is None else None,
            closure_delay_s=args.closure_delay,
            wrong_closure_fraction=args.wrong_closure_fraction,
            odometry_covariance=args.odometry_covariance,
            seed=args.seed,
            start_time_s=args.start_time,
            ground_truth_format=args.ground_truth_format,
        )
        if Path(args.output).exists():
            raise ValueError(f"{args.output} exists already (not overwriting)")
        result = write_bag(graph, args.output, config, truth, source)
        if args.write_params:
            result.write_parameters(args.write_params)
        if args.write_graph:
            from graph_slam_backend.io.g2o import write_g2o

            write_g2o(result.graph, args.write_graph)
    except (OSError, ValueError) as exc:
        print(f"make_bag: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(
            f"wrote {result.path}: {result.odometry_messages} odometry messages "
            f"({result.messages_per_node} per node, {result.graph.num_poses} nodes, "
            f"{result.node_period_ns / NS:g} s apart), {result.closure_messages} loop closures "
            f"({result.wrong_closures.size} wrong)"
            + (", ground truth" if result.ground_truth is not None else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
