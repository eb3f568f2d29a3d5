"""The messages of a bag made from a graph in bag form, computed as arrays.

The graph (:func:`~graph_slam_backend.bags.simulated.bag_form.bag_form`) has node ``k`` at stamp
``t_k = start + k * node_period``.  :func:`bag_messages` turns it into what the bag records
(the full description is in :mod:`graph_slam_backend.bags.simulated.make_bag`):

* the odometry timeline: ``m`` messages per node interval, the pose interpolated between the
  nodes as the back-end's odometry history does (exact at node stamps);
* their covariances, ``delta`` (the motion since the previous message, body frame, shared
  out so that the back-end's compounding gives back the edge covariance) or ``absolute``
  (the accumulated pose along the odom axes, grown by
  ``Cov_{k+1} = Ad(Z^-1) Cov_k Ad(Z^-1)^T + C_k`` at the nodes);
* the loop closures, placed at odometry stamps next to their nodes (never a node stamp when
  ``m >= 3``) and re-expressed there through the recorded odometry, so the back-end's
  re-anchoring gives back the graph edge; each is recorded ``closure_delay`` after its
  newer stamp.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from graph_slam_backend.bags.simulated.bag_form import edge_covariances, symmetric_part
from graph_slam_backend.bags.simulated.make_bag_config import MakeBagConfig
from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.noise.information import embed_2d
from graph_slam_backend.noise.propagation import body_to_parent_covariance, propagate_covariance

__all__ = ["BagMessages", "bag_messages"]

#: The make_bag command's logger (its warnings keep that name).
LOG = logging.getLogger("graph_slam_backend.bags.make_bag")


@dataclass(frozen=True)
class BagMessages:
    """The odometry (``M``) and loop-closure (``L``) messages of a bag, as arrays.

    Attributes
    ----------
    node_stamps_ns
        ``(N,)`` stamps of the graph nodes.
    node_period_ns, messages_per_node
        Time between nodes and odometry messages per node interval (``m``).
    odometry_stamps_ns
        ``(M,)`` stamps (= record times) of the odometry messages.
    odometry_poses7
        ``(M, 7)`` ROS poses of the base frame in the odom frame.
    odometry_covariances
        ``(M, 6, 6)`` ROS covariances (``delta`` or ``absolute``).
    closure_older, closure_newer
        ``(L,)`` indices of the odometry messages whose stamps a closure links
        (``t_i`` -> ``t_j``).
    closure_poses7
        ``(L, 7)`` pose at ``t_j`` in the robot frame at ``t_i``.
    closure_covariances
        ``(L, 6, 6)`` ROS covariances along the axes of the frame at ``t_i``.
    closure_log_ns
        ``(L,)`` record times of the closures.
    """

    node_stamps_ns: np.ndarray
    node_period_ns: int
    messages_per_node: int
    odometry_stamps_ns: np.ndarray
    odometry_poses7: np.ndarray
    odometry_covariances: np.ndarray
    closure_older: np.ndarray
    closure_newer: np.ndarray
    closure_poses7: np.ndarray
    closure_covariances: np.ndarray
    closure_log_ns: np.ndarray

    @property
    def closure_stamps_ns(self) -> np.ndarray:
        """``(L, 2)`` stamps ``(t_i, t_j)`` of the closure messages."""
        stamps = self.odometry_stamps_ns
        return np.stack([stamps[self.closure_older], stamps[self.closure_newer]], 1)


def bag_messages(graph: PoseGraph, config: MakeBagConfig, rng: np.random.Generator) -> BagMessages:
    """Build the messages that encode a graph in bag form (see the module docstring).

    Parameters
    ----------
    graph
        The graph in bag form, at least two poses.
    config
        Timing (rate, node period or duration, start time, closure delay) and the odometry
        covariance meaning.
    rng
        Random generator of the closure stamps.

    Returns
    -------
    BagMessages
    """
    dim, n = graph.dim, graph.num_poses
    period_ns = config.node_period_ns(n)
    m = config.messages_per_node(period_ns)
    if m < 3:
        LOG.warning(
            "%d odometry message(s) per node interval: some loop closure stamps fall on "
            "node stamps (use a higher --rate for stamps between nodes)", m,
        )
    start_ns = config.start_time_ns
    node_stamps = start_ns + np.arange(n, dtype=np.int64) * period_ns
    odo_edges = np.flatnonzero(graph.edge_kind == EdgeKind.ODOMETRY)
    loop_edges = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    covs = edge_covariances(graph)
    stamps, poses, k, j = _odometry_timeline(graph.poses, start_ns, period_ns, m, dim)
    rel = group(dim).between(graph.poses[np.where(j == 0, np.maximum(k - 1, 0), k)], poses)
    odo_meas, odo_cov = graph.measurements[odo_edges], covs[odo_edges]
    if config.odometry_covariance == "delta":
        cov = _delta_covariances(rel, k, j, m, odo_meas, odo_cov, dim)
    else:
        cov = _absolute_covariances(rel, k, j, m, odo_meas, odo_cov, poses, dim)
    ia, ib = _closure_message_indices(
        graph.edge_i[loop_edges], graph.edge_j[loop_edges], n, m, rng
    )
    z, loop_cov = _closure_measurements(graph, loop_edges, covs[loop_edges], poses[ia], poses[ib])
    return BagMessages(
        node_stamps_ns=node_stamps,
        node_period_ns=period_ns,
        messages_per_node=m,
        odometry_stamps_ns=stamps,
        odometry_poses7=group(dim).to_pose7(poses),
        odometry_covariances=_ros_covariance(cov, dim),
        closure_older=ia,
        closure_newer=ib,
        closure_poses7=group(dim).to_pose7(z),
        closure_covariances=_ros_covariance(loop_cov, dim),
        closure_log_ns=stamps[ib] + config.closure_delay_ns,
    )


def _ros_covariance(cov: np.ndarray, dim: int) -> np.ndarray:
    """ROS 6x6 covariances from tangent-space ones (2D: embedded, unused axes large)."""
    return embed_2d(cov) if dim == 2 else cov


def _closure_measurements(
    graph: PoseGraph, loop_edges: np.ndarray, cov: np.ndarray, o_i: np.ndarray, o_j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closure edges re-expressed between the odometry poses ``O(t_i)``, ``O(t_j)``.

    Returns the relative poses ``O(t_i)^-1 O_a Z O_b^-1 O(t_j)`` and their covariances along
    the axes of the frame at ``t_i`` (the edge covariance moved to ``t_j``'s body frame, then
    rotated into the message's parent frame).
    """
    lie, dim = group(graph.dim), graph.dim
    o_a, o_b = graph.poses[graph.edge_i[loop_edges]], graph.poses[graph.edge_j[loop_edges]]
    b_inv = lie.between(o_b, o_j)  # inv(O_b) O(t_j)
    z = lie.compose(lie.compose(lie.between(o_i, o_a), graph.measurements[loop_edges]), b_inv)
    c_body = propagate_covariance(cov, lie.adjoint(lie.inverse(b_inv)))
    return z, symmetric_part(body_to_parent_covariance(c_body, z, dim))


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
    """Split the edge covariances into per-message motion covariances that compound to them.

    This is the ``delta`` meaning of the odometry covariance; see the module docstring.
    """
    lie = group(dim)
    s_edge = propagate_covariance(odo_cov, lie.adjoint(odo_meas)) / m  # (N-1, d, d)
    out = np.empty((rel.shape[0],) + odo_cov.shape[1:])
    # message (k, j >= 1) closes the step j of interval k; (k, 0) is node k = step m of k-1.
    interval = np.where(j == 0, k - 1, k)
    first = interval < 0
    interval[first] = 0
    back = lie.adjoint(lie.inverse(rel))
    out[:] = propagate_covariance(s_edge[interval], back)
    if first.any():
        out[first] = s_edge[0]
    return symmetric_part(out)


def _absolute_covariances(
    rel: np.ndarray, k: np.ndarray, j: np.ndarray, m: int, odo_meas: np.ndarray,
    odo_cov: np.ndarray, poses: np.ndarray, dim: int,
) -> np.ndarray:
    """Accumulate pose covariances along the odom axes (``absolute``, see the module docstring)."""
    lie = group(dim)
    n = odo_meas.shape[0] + 1
    d = odo_cov.shape[-1]
    node_cov = np.empty((n, d, d))
    node_cov[0] = 0.01 * odo_cov[0] if odo_cov.shape[0] else np.eye(d) * 1e-6
    back_edge = lie.adjoint(lie.inverse(odo_meas))
    for q in range(n - 1):
        node_cov[q + 1] = propagate_covariance(node_cov[q], back_edge[q]) + odo_cov[q]
    s_edge = propagate_covariance(odo_cov, lie.adjoint(odo_meas))
    interval = np.where(j == 0, k - 1, k)
    steps = np.where(j == 0, m, j)
    first = interval < 0
    interval[first] = 0
    grow = node_cov[np.where(first, 0, interval)] + (steps / m)[:, None, None] * s_edge[interval]
    body = propagate_covariance(grow, lie.adjoint(lie.inverse(rel)))
    body = np.where(first[:, None, None], node_cov[0], body)
    # at node stamps use the recursion's value itself (exact)
    at_node = (j == 0) & ~first
    body[at_node] = node_cov[k[at_node]]
    parent = body_to_parent_covariance(symmetric_part(body), poses, dim)
    return symmetric_part(parent)


def _closure_message_indices(
    a: np.ndarray, b: np.ndarray, n: int, m: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Odometry message indices for the two stamps of each closure (next to the nodes)."""

    def near(node: np.ndarray) -> np.ndarray:
        """Pick a message index within half an interval of each node (never past the ends)."""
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
