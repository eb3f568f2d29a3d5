"""Write a rosbag2 (MCAP) bag as a SLAM front-end would have recorded it, from a pose graph.

``make_bag --from-g2o FILE | --simulate manhattan|helix [--rate HZ] [--duration S]
[--closure-delay S] [--wrong-closure-fraction F] [--odometry-covariance delta|absolute]
[--seed N] -o OUT``, also ``python -m graph_slam_backend.make_bag`` and
``ros2 run graph_slam_backend make_bag``.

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

The simulator (``--simulate``) is :func:`graph_slam_backend.eval.simulation.simulate`: odometry
and closure noise are drawn from the covariance whose inverse is the edge information, i.e.
the covariance written in the bag (per interval).  ``--wrong-closure-fraction`` replaces that
fraction of the closures by wrong ones (1.5-4 m and up to 90 degrees off), as a front-end
with perceptual aliasing would produce; they stay in :attr:`MakeBagResult.graph`.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graph_slam_backend.geometry import group, se2, se3
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.noise.information import (
    embed_2d,
    g2o_to_ros_covariance,
    ros_to_g2o_covariance,
)
from graph_slam_backend.noise.propagation import body_to_parent_covariance, propagate_covariance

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

LOG = logging.getLogger(__name__)
NS = 1_000_000_000


@dataclass
class MakeBagConfig:
    """Settings of :func:`write_bag`.

    Attributes
    ----------
    rate_hz
        Odometry message rate (Hz).
    node_period_s
        Time between graph nodes (s).  ``None``: ``duration_s / (N - 1)`` if a duration is
        given, else 1 s.
    duration_s
        Duration of the bag (s); with ``--simulate`` it sets the number of poses.
    closure_delay_s
        A loop closure is recorded this long after its newer stamp (s).
    wrong_closure_fraction
        Fraction of loop closures replaced by wrong ones.
    odometry_covariance
        ``'delta'`` or ``'absolute'`` (see the module docstring).
    seed
        Random seed (simulation, closure stamps, wrong closures).
    start_time_s
        Stamp of node 0 (s).
    ground_truth_format
        ``'poses'`` (PoseStamped stream) or ``'path'`` (one nav_msgs/Path).
    odometry_topic, loop_closure_topic, ground_truth_topic
        Topic names.
    odom_frame, base_frame, map_frame
        Frame ids (ground truth is written in ``map_frame``).
    """

    rate_hz: float = 10.0
    node_period_s: float | None = None
    duration_s: float | None = None
    closure_delay_s: float = 0.5
    wrong_closure_fraction: float = 0.0
    odometry_covariance: str = "delta"
    seed: int = 0
    start_time_s: float = 1000.0
    ground_truth_format: str = "poses"
    odometry_topic: str = "odometry"
    loop_closure_topic: str = "loop_closure"
    ground_truth_topic: str = "ground_truth"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    map_frame: str = "map"

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.node_period_s is not None and not self.node_period_s > 0:
            raise ValueError(f"node_period_s must be > 0, got {self.node_period_s}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if not self.closure_delay_s >= 0:
            raise ValueError(f"closure_delay_s must be >= 0, got {self.closure_delay_s}")
        if not 0.0 <= self.wrong_closure_fraction <= 1.0:
            raise ValueError(
                f"wrong_closure_fraction must be in [0, 1], got {self.wrong_closure_fraction}"
            )
        if self.odometry_covariance not in ("delta", "absolute"):
            raise ValueError(
                f"odometry_covariance must be delta or absolute, got {self.odometry_covariance!r}"
            )
        if self.ground_truth_format not in ("poses", "path"):
            raise ValueError(
                f"ground_truth_format must be poses or path, got {self.ground_truth_format!r}"
            )


@dataclass
class MakeBagResult:
    """What :func:`write_bag` wrote.

    Attributes
    ----------
    path
        The bag folder.
    graph
        The graph in bag form (see :func:`bag_form`): what a replay with
        :meth:`backend_parameters` rebuilds; compare with ``solver.optimize(graph)``.
    ground_truth
        True node poses ``(N, 3|7)`` or ``None``.
    node_stamps_ns
        ``(N,)`` stamps of the nodes.
    node_period_ns, messages_per_node
        Timing of the odometry.
    odometry_messages, closure_messages
        Message counts.
    wrong_closures
        Edge indices (in :attr:`graph`) of the closures made wrong on purpose.
    closure_stamps_ns
        ``(L, 2)`` stamps ``(t_i, t_j)`` of the closure messages.
    config
        The settings used.
    """

    path: Path
    graph: PoseGraph
    ground_truth: np.ndarray | None
    node_stamps_ns: np.ndarray
    node_period_ns: int
    messages_per_node: int
    odometry_messages: int
    closure_messages: int
    wrong_closures: np.ndarray
    closure_stamps_ns: np.ndarray
    config: MakeBagConfig = field(default_factory=MakeBagConfig)

    def backend_parameters(self, **overrides: object) -> dict:
        """Back-end parameters under which the replay rebuilds :attr:`graph` exactly.

        Every node becomes a keyframe (time criterion = node period; distance and angle
        criteria off), the whole odometry is kept for re-anchoring, the variance limits are
        wide enough not to clamp any edge covariance, and the optimization is plain least
        squares (no robust kernel, no loop-closure consistency gate), as
        ``solver.optimize(graph)``.
        """
        covs = edge_covariances(self.graph)
        diag = np.diagonal(covs, axis1=1, axis2=2) if covs.size else np.ones((1, 1))
        params: dict = {
            "mode": "2d" if self.graph.dim == 2 else "3d",
            "odom_frame": self.config.odom_frame,
            "base_frame": self.config.base_frame,
            "map_frame": self.config.map_frame,
            "keyframe_distance": math.inf,
            "keyframe_angle": 4.0,
            "keyframe_time": self.node_period_ns / NS,
            "odometry_covariance": self.config.odometry_covariance,
            "odometry_history_seconds": math.inf,
            "odometry_history_size": max(20000, self.odometry_messages + 16),
            "closure_queue_size": max(100, self.closure_messages + 1),
            "min_variance": float(min(1e-9, 0.01 * diag.min())),
            "max_variance": float(max(1e6, 100.0 * diag.max())),
            "relative_covariance_floor": float(min(1e-6, 1e-4 * diag.min())),
            "max_iterations": 100,
        }
        # plain least squares, as solver.optimize on the graph: no kernel, no consistency gate
        from graph_slam_backend.backend.config import BackendConfig

        fields = BackendConfig.__dataclass_fields__
        for name, value in (("loop_closure_kernel", "none"), ("odometry_kernel", "none"),
                            ("loop_closure_max_error", 0.0)):
            if name in fields:
                params[name] = value
        params.update(overrides)
        return params

    def backend_config(self, **overrides: object):  # -> BackendConfig
        """:meth:`backend_parameters` as a back-end configuration (``BackendConfig``)."""
        from graph_slam_backend.backend.config import BackendConfig

        return BackendConfig(**self.backend_parameters(**overrides))

    def write_parameters(self, path: str | Path, **overrides: object) -> Path:
        """Write :meth:`backend_parameters` as a ROS 2 parameters file (``/**`` key)."""
        from graph_slam_backend.backend.config import parameters_yaml

        path = Path(path)
        path.write_text(parameters_yaml(self.backend_config(**overrides)))
        return path


# ------------------------------------------------------------------------ graph helpers
def _lie(dim: int):
    return se2 if dim == 2 else se3


def edge_covariances(graph: PoseGraph) -> np.ndarray:
    """ROS-ordered body-frame covariances ``(M, d, d)`` of the edges (inverse information).

    2D: ``inv(information)`` over ``(x, y, yaw)``.  3D: the g2o information is over
    ``(t, quaternion vector)``, so ``Cov_ros = J^-1 inv(information) J^-1``
    (:func:`graph_slam_backend.noise.information.g2o_to_ros_covariance`).
    """
    if graph.num_edges == 0:
        return np.zeros((0, graph.tangent_size, graph.tangent_size))
    cov = np.linalg.inv(graph.information)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return cov if graph.dim == 2 else g2o_to_ros_covariance(cov)


def _information_from_covariance(cov: np.ndarray, dim: int) -> np.ndarray:
    c = cov if dim == 2 else ros_to_g2o_covariance(cov)
    info = np.linalg.inv(c)
    return 0.5 * (info + np.swapaxes(info, -1, -2))


def bag_form(graph: PoseGraph) -> PoseGraph:
    """The graph as a bag can carry it: an odometry chain plus older -> newer closures.

    Nodes keep their order (internal index ``k`` = node ``k``).  For every ``k`` the first
    edge between ``k`` and ``k+1`` is the odometry edge (inverted if stored ``k+1 -> k``);
    all other edges are loop closures, inverted when stored newer -> older
    (``Z' = Z^-1``, ``Cov' = Ad(Z) Cov Ad(Z)^T`` in the ROS tangent order, the first-order
    equivalent of the reversed edge).  Poses start at node 0's pose composed with the
    odometry (what the back-end's keyframes start from); no pose is fixed (the solver then
    holds pose 0, as the back-end does).

    Raises
    ------
    ValueError
        If some consecutive nodes have no edge between them or an edge is a self loop.
    """
    dim, n = graph.dim, graph.num_poses
    lie = _lie(dim)
    i, j = graph.edge_i.copy(), graph.edge_j.copy()
    if np.any(i == j):
        raise ValueError("the graph has a self-loop edge")
    meas = graph.measurements.copy()
    cov = edge_covariances(graph)
    flip = i > j
    if flip.any():
        z = meas[flip]
        ad = group(dim).adjoint(z)
        cov[flip] = propagate_covariance(cov[flip], ad)
        meas[flip] = lie.inverse(z)
        i[flip], j[flip] = j[flip], i[flip].copy()
    lo = np.minimum(i, j)
    consecutive = (j - i) == 1
    # first edge of each consecutive pair is odometry
    odometry_edge = np.full(max(n - 1, 0), -1, dtype=np.int64)
    for e in np.flatnonzero(consecutive)[::-1]:
        odometry_edge[lo[e]] = e
    missing = np.flatnonzero(odometry_edge < 0)
    if missing.size:
        raise ValueError(
            f"no edge between consecutive nodes {int(missing[0])} and {int(missing[0]) + 1} "
            f"({missing.size} gaps): the odometry chain is broken"
        )
    is_odo = np.zeros(graph.num_edges, dtype=bool)
    is_odo[odometry_edge] = True
    closures = np.flatnonzero(~is_odo)
    odo_meas = meas[odometry_edge]
    poses = np.empty((n, graph.pose_size))
    poses[0] = graph.poses[0]
    for k in range(n - 1):  # sequential by nature; setup only
        poses[k + 1] = lie.compose(poses[k], odo_meas[k])
    if dim == 3:
        poses[:, 3:] = se3.normalize_quat(poses[:, 3:])
    out = PoseGraph(dim)
    out.add_poses(poses, vertex_ids=graph.vertex_ids.copy())
    order = np.concatenate([odometry_edge, closures])
    kinds = np.concatenate([
        np.full(odometry_edge.size, EdgeKind.ODOMETRY),
        np.full(closures.size, EdgeKind.LOOP_CLOSURE),
    ]).astype(np.int8)
    out.add_edges(i[order], j[order], meas[order],
                  _information_from_covariance(cov[order], dim), kinds)
    return out


def corrupt_closures(graph: PoseGraph, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Make a fraction of the loop closures wrong, in place; return their edge indices.

    A wrong closure's measurement is composed with a random offset of 1.5-4 m (random
    direction; in the plane in 2D) and a rotation of up to 90 degrees; its information is
    kept (a confident, wrong match).
    """
    loops = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    count = int(round(fraction * loops.size))
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    chosen = np.sort(rng.choice(loops, size=count, replace=False))
    length = rng.uniform(1.5, 4.0, size=count)
    angle = rng.uniform(-0.5 * np.pi, 0.5 * np.pi, size=count)
    if graph.dim == 2:
        heading = rng.uniform(-np.pi, np.pi, size=count)
        offset = np.stack([length * np.cos(heading), length * np.sin(heading), angle], 1)
        new = se2.compose(graph.measurements[chosen], offset)
    else:
        direction = rng.normal(size=(count, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        axis = rng.normal(size=(count, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        offset = np.concatenate(
            [direction * length[:, None], se3.from_rotation_vector(axis * angle[:, None])], 1
        )
        new = se3.compose(graph.measurements[chosen], offset)
    graph.measurements[chosen] = new
    return chosen


def simulate_source(
    scenario: str, num_poses: int, seed: int = 0
) -> tuple[PoseGraph, np.ndarray]:
    """A simulated graph (``manhattan`` 2D or ``helix`` 3D) and its ground truth."""
    from graph_slam_backend.eval.simulation import SimulationConfig, simulate

    sim = simulate(SimulationConfig(scenario=scenario, num_poses=int(num_poses), seed=seed))
    return sim.graph, sim.ground_truth


# ------------------------------------------------------------------------------ timing
def _node_period_ns(config: MakeBagConfig, num_poses: int) -> int:
    if config.node_period_s is not None:
        period = config.node_period_s
    elif config.duration_s is not None and num_poses > 1:
        period = config.duration_s / (num_poses - 1)
    else:
        period = 1.0
    period_ns = int(round(period * NS))
    if period_ns <= 0:
        raise ValueError(f"node period {period} s is too short")
    return period_ns


def _odometry_timeline(
    node_poses: np.ndarray, start_ns: int, period_ns: int, m: int, dim: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stamps ``(M,)``, poses ``(M, p)``, interval index ``(M,)`` and step ``j`` ``(M,)``."""
    n = node_poses.shape[0]
    k = np.repeat(np.arange(n - 1), m)
    j = np.tile(np.arange(m), n - 1)
    k = np.concatenate([k, [n - 1]])
    j = np.concatenate([j, [0]])
    stamps = start_ns + k * period_ns + (j * period_ns) // m
    s = j / m
    nxt = np.minimum(k + 1, n - 1)
    poses = group(dim).interpolate(node_poses[k], node_poses[nxt], s)
    return stamps.astype(np.int64), poses, k, j


def _delta_covariances(
    rel: np.ndarray, k: np.ndarray, j: np.ndarray, m: int, odo_meas: np.ndarray,
    odo_cov: np.ndarray, dim: int,
) -> np.ndarray:
    """Per-message motion covariances whose compounding gives the edge covariances."""
    lie = _lie(dim)
    s_edge = propagate_covariance(odo_cov, group(dim).adjoint(odo_meas)) / m  # (N-1, d, d)
    out = np.empty((rel.shape[0],) + odo_cov.shape[1:])
    # message (k, j >= 1) closes the step j of interval k; (k, 0) is node k = step m of k-1.
    interval = np.where(j == 0, k - 1, k)
    first = interval < 0
    interval[first] = 0
    back = group(dim).adjoint(lie.inverse(rel))
    out[:] = propagate_covariance(s_edge[interval], back)
    if first.any():
        out[first] = s_edge[0]
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def _absolute_covariances(
    rel: np.ndarray, k: np.ndarray, j: np.ndarray, m: int, odo_meas: np.ndarray,
    odo_cov: np.ndarray, poses: np.ndarray, dim: int,
) -> np.ndarray:
    """Accumulated pose covariances along the odom axes (see the module docstring)."""
    lie = _lie(dim)
    n = odo_meas.shape[0] + 1
    d = odo_cov.shape[-1]
    node_cov = np.empty((n, d, d))
    node_cov[0] = 0.01 * odo_cov[0] if odo_cov.shape[0] else np.eye(d) * 1e-6
    back_edge = group(dim).adjoint(lie.inverse(odo_meas))
    for q in range(n - 1):
        node_cov[q + 1] = propagate_covariance(node_cov[q], back_edge[q]) + odo_cov[q]
    s_edge = propagate_covariance(odo_cov, group(dim).adjoint(odo_meas))
    interval = np.where(j == 0, k - 1, k)
    steps = np.where(j == 0, m, j)
    first = interval < 0
    interval[first] = 0
    grow = node_cov[np.where(first, 0, interval)] + (steps / m)[:, None, None] * s_edge[interval]
    body = propagate_covariance(grow, group(dim).adjoint(lie.inverse(rel)))
    body = np.where(first[:, None, None], node_cov[0], body)
    # at node stamps use the recursion's value itself (exact)
    at_node = (j == 0) & ~first
    body[at_node] = node_cov[k[at_node]]
    parent = body_to_parent_covariance(0.5 * (body + np.swapaxes(body, -1, -2)), poses, dim)
    return 0.5 * (parent + np.swapaxes(parent, -1, -2))


def _closure_message_indices(
    a: np.ndarray, b: np.ndarray, n: int, m: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Odometry message indices for the two stamps of each closure (next to the nodes)."""
    def near(node: np.ndarray) -> np.ndarray:
        idx = node * m  # message index of the node itself
        forward_max = m // 2  # offsets up to half an interval stay nearest (ties: older)
        backward_max = m - m // 2 - 1
        off = np.zeros(node.shape, dtype=np.int64)
        can_forward = (node < n - 1) & (forward_max >= 1)
        if can_forward.any():
            off[can_forward] = rng.integers(1, forward_max + 1, size=int(can_forward.sum()))
        back = (node == n - 1) & (backward_max >= 1) & (node > 0)
        if back.any():
            off[back] = -rng.integers(1, backward_max + 1, size=int(back.sum()))
        return idx + off

    return near(a), near(b)


# ------------------------------------------------------------------------------ writer
def write_bag(
    graph: PoseGraph,
    out: str | Path,
    config: MakeBagConfig | None = None,
    ground_truth: np.ndarray | None = None,
    source: str = "",
) -> MakeBagResult:
    """Write the bag of a pose graph (see the module docstring).

    Parameters
    ----------
    graph
        Source graph; it is brought into :func:`bag_form` first (not modified).
    out
        Bag folder to create (must not exist).
    config
        Settings; ``wrong_closure_fraction`` corrupts closures of the bag-form copy.
    ground_truth
        True node poses ``(N, 3|7)`` (written as the ground-truth topic), or ``None``.
    source
        Description recorded in ``metadata.yaml``'s ``custom_data``.

    Returns
    -------
    MakeBagResult
    """
    from graph_slam_backend.bags.bag_io import LATCHED_QOS, BagWriter, make_qos
    from graph_slam_backend.geometry import pose_to_pose7
    from msg_adapters import (
        RosbagsTypes,
        format_frame_id_stamp,
        make_path,
        make_pose_stamped,
        make_pose_with_covariance_stamped,
    )

    cfg = config or MakeBagConfig()
    rng = np.random.default_rng(cfg.seed)
    bg = bag_form(graph)
    wrong = corrupt_closures(bg, cfg.wrong_closure_fraction, rng)
    dim, n = bg.dim, bg.num_poses
    if n < 2:
        raise ValueError("the graph needs at least two poses")
    lie = _lie(dim)
    period_ns = _node_period_ns(cfg, n)
    m = max(1, int(round(cfg.rate_hz * period_ns / NS)))
    if m < 3:
        LOG.warning(
            "%d odometry message(s) per node interval: some loop closure stamps fall on "
            "node stamps (use a higher --rate for stamps between nodes)", m,
        )
    start_ns = int(round(cfg.start_time_s * NS))
    node_stamps = start_ns + np.arange(n, dtype=np.int64) * period_ns

    odo_edges = np.flatnonzero(bg.edge_kind == EdgeKind.ODOMETRY)
    loop_edges = np.flatnonzero(bg.edge_kind == EdgeKind.LOOP_CLOSURE)
    covs = edge_covariances(bg)
    odo_meas, odo_cov = bg.measurements[odo_edges], covs[odo_edges]
    node_poses = bg.poses.copy()
    stamps, poses, k, j = _odometry_timeline(node_poses, start_ns, period_ns, m, dim)
    rel = lie.between(node_poses[np.where(j == 0, np.maximum(k - 1, 0), k)], poses)
    if cfg.odometry_covariance == "delta":
        cov = _delta_covariances(rel, k, j, m, odo_meas, odo_cov, dim)
    else:
        cov = _absolute_covariances(rel, k, j, m, odo_meas, odo_cov, poses, dim)
    cov6 = embed_2d(cov) if dim == 2 else cov

    # Loop closures, re-expressed at stamps next to the nodes.
    a, b = bg.edge_i[loop_edges], bg.edge_j[loop_edges]
    ia, ib = _closure_message_indices(a, b, n, m, rng)
    o_a, o_b = node_poses[a], node_poses[b]
    o_i, o_j = poses[ia], poses[ib]
    b_inv = lie.between(o_b, o_j)  # inv(O_b) O(t_j)
    z = lie.compose(lie.compose(lie.between(o_i, o_a), bg.measurements[loop_edges]), b_inv)
    c_kl = covs[loop_edges]
    c_body = propagate_covariance(c_kl, group(dim).adjoint(lie.inverse(b_inv)))
    c_parent = body_to_parent_covariance(c_body, z, dim)
    c_parent = 0.5 * (c_parent + np.swapaxes(c_parent, -1, -2))
    loop_cov6 = embed_2d(c_parent) if dim == 2 else c_parent
    delay_ns = int(round(cfg.closure_delay_s * NS))
    closure_log = stamps[ib] + delay_ns

    types = RosbagsTypes()
    out = Path(out)
    custom = {
        "generator": "graph_slam_backend.bags.make_bag",
        "source": source or "graph",
        "mode": "2d" if dim == 2 else "3d",
        "nodes": str(n),
        "node_period_ns": str(period_ns),
        "messages_per_node": str(m),
        "odometry_covariance": cfg.odometry_covariance,
        "closures": str(loop_edges.size),
        "wrong_closures": str(wrong.size),
        "seed": str(cfg.seed),
    }
    poses7 = pose_to_pose7(poses, dim)
    z7 = pose_to_pose7(z, dim)
    events: list[tuple[int, int, int]] = []  # (log time, order, index)
    events.extend(zip(stamps.tolist(), [0] * stamps.size, range(stamps.size), strict=True))
    events.extend(
        zip(closure_log.tolist(), [1] * closure_log.size, range(closure_log.size), strict=True)
    )
    gt7 = None
    if ground_truth is not None:
        gt = np.asarray(ground_truth, dtype=float)
        if gt.shape != (n, bg.pose_size):
            raise ValueError(f"ground truth must be ({n}, {bg.pose_size}), got {gt.shape}")
        gt7 = pose_to_pose7(gt, dim)
        if cfg.ground_truth_format == "poses":
            events.extend(zip(node_stamps.tolist(), [2] * n, range(n), strict=True))
        else:
            events.append((int(max(stamps[-1], closure_log.max(initial=0))), 3, 0))
    events.sort()

    odo_type = "geometry_msgs/msg/PoseWithCovarianceStamped"
    with BagWriter(out, typestore=types.typestore, custom_data=custom) as writer:
        writer.add_topic(cfg.odometry_topic, odo_type)
        writer.add_topic(cfg.loop_closure_topic, odo_type, make_qos(depth=100))
        if gt7 is not None:
            if cfg.ground_truth_format == "poses":
                writer.add_topic(cfg.ground_truth_topic, "geometry_msgs/msg/PoseStamped")
            else:
                writer.add_topic(cfg.ground_truth_topic, "nav_msgs/msg/Path", LATCHED_QOS)
        st_list = stamps.tolist()
        for log_time, kind, idx in events:
            if kind == 0:
                msg = make_pose_with_covariance_stamped(
                    types, st_list[idx], cfg.odom_frame, poses7[idx], cov6[idx])
                writer.write(cfg.odometry_topic, log_time, msg)
            elif kind == 1:
                msg = make_pose_with_covariance_stamped(
                    types, st_list[ib[idx]], format_frame_id_stamp(st_list[ia[idx]]),
                    z7[idx], loop_cov6[idx])
                writer.write(cfg.loop_closure_topic, log_time, msg)
            elif kind == 2:
                msg = make_pose_stamped(types, int(node_stamps[idx]), cfg.map_frame, gt7[idx])
                writer.write(cfg.ground_truth_topic, log_time, msg)
            else:
                msg = make_path(types, log_time, cfg.map_frame, node_stamps, gt7)
                writer.write(cfg.ground_truth_topic, log_time, msg)
    return MakeBagResult(
        path=out,
        graph=bg,
        ground_truth=None if ground_truth is None else np.asarray(ground_truth, dtype=float),
        node_stamps_ns=node_stamps,
        node_period_ns=period_ns,
        messages_per_node=m,
        odometry_messages=int(stamps.size),
        closure_messages=int(loop_edges.size),
        wrong_closures=wrong,
        closure_stamps_ns=np.stack([stamps[ia], stamps[ib]], 1),
        config=cfg,
    )


# ------------------------------------------------------------------------------ CLI
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the command."""
    parser = argparse.ArgumentParser(
        prog="make_bag",
        description="Write a rosbag2 (MCAP) bag of odometry and loop closures from a pose "
        "graph (g2o file or simulation), as a front-end would have recorded it.",
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-g2o", metavar="FILE", help="source pose graph (g2o)")
    src.add_argument("--simulate", choices=("manhattan", "helix"),
                     help="simulate a 2D grid walk or a 3D helix (with ground truth)")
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
            graph, truth = simulate_source(args.simulate, num, args.seed)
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
