"""A pose graph in the form a bag carries it: an odometry chain plus older -> newer closures.

:func:`bag_form` takes any pose graph whose consecutive nodes are linked and returns the
graph a bag of odometry and loop-closure messages encodes (what the back-end rebuilds when
it replays that bag, see :mod:`graph_slam_backend.bags.simulated.make_bag`);
:func:`edge_covariances`
gives the ROS-ordered edge covariances those messages carry, and :func:`corrupt_closures`
turns some closures into wrong ones (outliers) as a front-end with perceptual aliasing
would.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import group, se3
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.noise.information import g2o_to_ros_covariance, ros_to_g2o_covariance
from graph_slam_backend.noise.propagation import propagate_covariance

__all__ = ["bag_form", "corrupt_closures", "edge_covariances", "symmetric_part"]


def symmetric_part(matrices: np.ndarray) -> np.ndarray:
    """Return the symmetric part ``(A + A^T) / 2`` of a batch of square matrices ``(..., d, d)``."""
    return 0.5 * (matrices + np.swapaxes(matrices, -1, -2))


def edge_covariances(graph: PoseGraph) -> np.ndarray:
    """ROS-ordered body-frame covariances ``(M, d, d)`` of the edges (inverse information).

    2D: ``inv(information)`` over ``(x, y, yaw)``.  3D: the g2o information is over
    ``(t, quaternion vector)``, so ``Cov_ros = J^-1 inv(information) J^-1``
    (:func:`graph_slam_backend.noise.information.g2o_to_ros_covariance`).

    Parameters
    ----------
    graph
        Any pose graph.

    Returns
    -------
    numpy.ndarray
        ``(M, d, d)``, ``d`` the tangent size (3 or 6); ``(0, d, d)`` without edges.
    """
    if graph.num_edges == 0:
        return np.zeros((0, graph.tangent_size, graph.tangent_size))
    cov = symmetric_part(np.linalg.inv(graph.information))
    return cov if graph.dim == 2 else g2o_to_ros_covariance(cov)


def _information_from_covariance(cov: np.ndarray, dim: int) -> np.ndarray:
    """Inverse of :func:`edge_covariances`: edge information from ROS-ordered covariances."""
    c = cov if dim == 2 else ros_to_g2o_covariance(cov)
    return symmetric_part(np.linalg.inv(c))


def _odometry_edges(i: np.ndarray, j: np.ndarray, num_poses: int) -> np.ndarray:
    """For every ``k``, the first edge ``k -> k+1`` (edges already older -> newer).

    Raises
    ------
    ValueError
        If some consecutive nodes have no edge between them.
    """
    odometry_edge = np.full(max(num_poses - 1, 0), -1, dtype=np.int64)
    for e in np.flatnonzero((j - i) == 1)[::-1]:
        odometry_edge[i[e]] = e
    missing = np.flatnonzero(odometry_edge < 0)
    if missing.size:
        raise ValueError(
            f"no edge between consecutive nodes {int(missing[0])} and {int(missing[0]) + 1} "
            f"({missing.size} gaps): the odometry chain is broken"
        )
    return odometry_edge


def bag_form(graph: PoseGraph) -> PoseGraph:
    """Reshape the graph as a bag can carry it: an odometry chain plus older -> newer closures.

    Nodes keep their order (internal index ``k`` = node ``k``).  For every ``k`` the first
    edge between ``k`` and ``k+1`` is the odometry edge (inverted if stored ``k+1 -> k``);
    all other edges are loop closures, inverted when stored newer -> older
    (``Z' = Z^-1``, ``Cov' = Ad(Z) Cov Ad(Z)^T`` in the ROS tangent order, the first-order
    equivalent of the reversed edge).  Poses start at node 0's pose composed with the
    odometry (what the back-end's keyframes start from); no pose is fixed (the solver then
    holds pose 0, as the back-end does).

    Parameters
    ----------
    graph
        Source graph (not modified).

    Returns
    -------
    PoseGraph
        A new graph: the odometry edges first (kind ``ODOMETRY``, in node order), then the
        closures (kind ``LOOP_CLOSURE``, in their original order).

    Raises
    ------
    ValueError
        If some consecutive nodes have no edge between them or an edge is a self loop.
    """
    dim, n = graph.dim, graph.num_poses
    lie = group(dim)
    i, j = graph.edge_i.copy(), graph.edge_j.copy()
    if np.any(i == j):
        raise ValueError("the graph has a self-loop edge")
    meas = graph.measurements.copy()
    cov = edge_covariances(graph)
    flip = i > j
    if flip.any():
        z = meas[flip]
        cov[flip] = propagate_covariance(cov[flip], lie.adjoint(z))
        meas[flip] = lie.inverse(z)
        i[flip], j[flip] = j[flip], i[flip].copy()
    odometry_edge = _odometry_edges(i, j, n)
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


def _random_offsets(
    dim: int, length: np.ndarray, angle: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Draw poses ``length`` away in a random direction, rotated by ``angle``.

    In 2D the direction is in the plane and the rotation is about z; in 3D the rotation is
    about a random axis.
    """
    count = length.size
    if dim == 2:
        heading = rng.uniform(-np.pi, np.pi, size=count)
        return np.stack([length * np.cos(heading), length * np.sin(heading), angle], 1)
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    axis = rng.normal(size=(count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return np.concatenate(
        [direction * length[:, None], se3.from_rotation_vector(axis * angle[:, None])], 1
    )


def corrupt_closures(graph: PoseGraph, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Make a fraction of the loop closures wrong, in place; return their edge indices.

    A wrong closure's measurement is composed with a random offset of 1.5-4 m (random
    direction; in the plane in 2D) and a rotation of up to 90 degrees; its information is
    kept (a confident, wrong match).

    Parameters
    ----------
    graph
        Graph whose ``LOOP_CLOSURE`` edges may be changed.
    fraction
        Share of the closures to corrupt (rounded to a count).
    rng
        Random generator (the choice and the offsets).

    Returns
    -------
    numpy.ndarray
        Sorted edge indices of the corrupted closures.
    """
    loops = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    count = int(round(fraction * loops.size))
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    chosen = np.sort(rng.choice(loops, size=count, replace=False))
    length = rng.uniform(1.5, 4.0, size=count)
    angle = rng.uniform(-0.5 * np.pi, 0.5 * np.pi, size=count)
    offset = _random_offsets(graph.dim, length, angle, rng)
    graph.measurements[chosen] = group(graph.dim).compose(graph.measurements[chosen], offset)
    return chosen
