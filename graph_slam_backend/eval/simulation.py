"""Synthetic pose graphs with ground truth, for tests, the demo and benchmarks.

Two scenarios, each with odometry edges between consecutive poses and loop closures between
poses that revisit a place:

* ``manhattan``: a 2D walk on a unit grid (turns of +-90 degrees), like the M3500 dataset.
* ``helix``: a 3D multi-storey helix (a parking garage ramp), with closures between storeys.

Measurements are the ground-truth relative poses perturbed by noise drawn from the covariance
whose inverse is the edge's information, so chi2 at the ground truth is chi-square
distributed. All randomness comes from the ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph


@dataclass
class SimulationConfig:
    """Settings of :func:`simulate`.

    Attributes
    ----------
    scenario : str
        ``"manhattan"`` (2D) or ``"helix"`` (3D).
    num_poses : int
        Length of the trajectory.
    translation_sigma, rotation_sigma : float
        Standard deviations of the odometry and closure noise (m, rad).
    closure_radius : float
        Poses closer than this (m) to an earlier pose at least ``min_closure_gap`` steps back
        get a loop closure to it.
    min_closure_gap : int
        Minimum index distance of a loop closure.
    max_closures_per_pose : int
        At most this many closures from one pose.
    seed : int
        Seed of the random generator.

    """

    scenario: str = "manhattan"
    num_poses: int = 500
    translation_sigma: float = 0.05
    rotation_sigma: float = 0.01
    closure_radius: float = 0.6
    min_closure_gap: int = 10
    max_closures_per_pose: int = 1
    seed: int = 0


@dataclass
class SimulatedGraph:
    """A simulated graph: the graph (initialized from odometry) and the ground truth."""

    graph: PoseGraph
    ground_truth: np.ndarray


def manhattan_ground_truth(num_poses: int, rng: np.random.Generator) -> np.ndarray:
    """Return a 2D grid walk ``(N, 3)``: unit steps, turning +-90 degrees at random corners."""
    headings = np.zeros(num_poses)
    turns = rng.choice([-1.0, 0.0, 0.0, 1.0], size=num_poses) * (np.pi / 2)
    turns[0] = 0.0
    headings = se2.wrap_angle(np.cumsum(turns))
    steps = np.stack([np.cos(headings), np.sin(headings)], 1)
    steps[0] = 0.0
    xy = np.cumsum(np.round(steps), axis=0)
    # Keep the walk near the origin so it revisits places: fold it into a 12 x 12 block.
    xy = np.abs((xy + 12) % 24 - 12)
    out = np.column_stack([xy, headings])
    return out


def helix_ground_truth(num_poses: int, poses_per_turn: int = 40, radius: float = 5.0,
                       rise_per_turn: float = 1.5) -> np.ndarray:
    """Return a 3D helix ``(N, 7)``: the robot faces along the ramp, climbing each turn."""
    k = np.arange(num_poses)
    angle = 2.0 * np.pi * k / poses_per_turn
    pos = np.stack([radius * np.cos(angle), radius * np.sin(angle),
                    rise_per_turn * k / poses_per_turn], 1)
    yaw = angle + np.pi / 2
    pitch = np.full(num_poses, -np.arctan2(rise_per_turn, 2 * np.pi * radius))
    qz = se3.from_rotation_vector(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], 1))
    qy = se3.from_rotation_vector(np.stack([np.zeros_like(pitch), pitch, np.zeros_like(pitch)],
                                           1))
    return np.concatenate([pos, se3.quat_multiply(qz, qy)], 1)


def _closure_pairs(positions: np.ndarray, cfg: SimulationConfig) -> np.ndarray:
    """Return ``(L, 2)`` index pairs ``(older, newer)`` of places revisited."""
    diff = positions[:, None, :] - positions[None, :, :]
    near = np.einsum("ijk,ijk->ij", diff, diff) < cfg.closure_radius**2
    idx = np.arange(positions.shape[0])
    near &= (idx[:, None] - idx[None, :]) >= cfg.min_closure_gap  # row newer than column
    newer, older = np.nonzero(near)
    # Keep the first few closures of every newer pose.
    order = np.lexsort((older, newer))
    newer, older = newer[order], older[order]
    rank = np.arange(newer.shape[0]) - np.searchsorted(newer, newer)
    keep = rank < cfg.max_closures_per_pose
    return np.stack([older[keep], newer[keep]], 1)


def simulation_sigmas(dim: int, translation_sigma: float, rotation_sigma: float) -> np.ndarray:
    """Return the per-axis noise standard deviations, ``(3,)`` in 2D or ``(6,)`` in 3D.

    In 3D the rotation sigma is that of the rotation vector.
    """
    rotations = 1 if dim == 2 else 3
    return np.array([translation_sigma] * dim + [rotation_sigma] * rotations)


def _noise_and_information(dim: int, count: int, cfg: SimulationConfig,
                           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Return noise tangent vectors ``(count, d)`` and the matching information ``(count, d, d)``.

    In 3D the rotation noise is drawn on the rotation vector (sigma ``rotation_sigma``); the
    information is expressed over the quaternion vector part, whose sigma is half of it.
    """
    sigma = simulation_sigmas(dim, cfg.translation_sigma, cfg.rotation_sigma)
    noise = rng.normal(size=(count, sigma.shape[0])) * sigma
    param_sigma = sigma.copy()
    if dim == 3:
        param_sigma[3:] *= 0.5
    info = np.broadcast_to(np.diag(1.0 / param_sigma**2), (count,) + (sigma.shape[0],) * 2)
    return noise, info.copy()


def perturb_measurements(dim: int, relative: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Return relative poses ``(K, pose_size)`` perturbed on the right by tangent ``noise``."""
    if dim == 2:
        return se2.compose(relative, noise)
    step = np.concatenate([noise[:, :3], se3.from_rotation_vector(noise[:, 3:])], 1)
    return se3.compose(relative, step)


def simulate(config: SimulationConfig | None = None) -> SimulatedGraph:
    """Simulate a pose graph; its initial estimate is the composed noisy odometry.

    Returns
    -------
    SimulatedGraph
        The graph (pose 0 at the ground truth, not marked fixed) and the ground truth.

    """
    cfg = config or SimulationConfig()
    rng = np.random.default_rng(cfg.seed)
    if cfg.scenario == "manhattan":
        truth, dim = manhattan_ground_truth(cfg.num_poses, rng), 2
    elif cfg.scenario == "helix":
        truth, dim = helix_ground_truth(cfg.num_poses), 3
    else:
        raise ValueError(f"unknown scenario {cfg.scenario!r}: expected manhattan or helix")
    n = truth.shape[0]
    pairs = _closure_pairs(truth[:, :2], cfg)  # revisits in the plan view: storeys too
    i = np.concatenate([np.arange(n - 1), pairs[:, 0]])
    j = np.concatenate([np.arange(1, n), pairs[:, 1]])
    kind = np.concatenate([np.full(n - 1, EdgeKind.ODOMETRY), np.full(len(pairs),
                                                                      EdgeKind.LOOP_CLOSURE)])
    noise, info = _noise_and_information(dim, i.shape[0], cfg, rng)
    return noisy_graph(truth, i, j, kind.astype(np.int8), noise, info)


def dead_reckoning(start: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Return the poses ``(K + 1, p)`` reached from ``start`` through the relative ``steps``.

    Pose ``k`` is ``start * steps[0] * ... * steps[k - 1]`` (2D or 3D, by the pose size).  The
    running products are formed by doubling (pass ``d`` composes each product with the one
    ``2^d`` steps before it): ``ceil(log2 K)`` batched compositions, no loop over poses.
    Rounding differs from composing one step at a time by a few ulps, not more.
    """
    steps = np.asarray(steps, float)
    lie = se2 if steps.shape[-1] == 3 else se3
    out = np.concatenate([np.asarray(start, float)[None], steps])
    shift = 1
    while shift < out.shape[0]:
        out[shift:] = lie.compose(out[:-shift], out[shift:])
        shift *= 2
    return out


def noisy_graph(truth: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray, kind: np.ndarray,
                noise: np.ndarray, information: np.ndarray) -> SimulatedGraph:
    """Return the graph of the true relative poses perturbed by ``noise``, and the truth.

    The first ``N - 1`` edges must be the odometry ``k -> k+1``; the estimate starts at the
    first true pose composed with the noisy odometry (dead reckoning).
    """
    dim = 2 if truth.shape[1] == 3 else 3
    lie = se2 if dim == 2 else se3
    meas = perturb_measurements(dim, lie.between(truth[edge_i], truth[edge_j]), noise)
    initial = dead_reckoning(truth[0], meas[:truth.shape[0] - 1])
    graph = PoseGraph(dim)
    graph.add_poses(initial)
    graph.add_edges(edge_i, edge_j, meas, information, kind)
    return SimulatedGraph(graph, truth)


def add_wrong_closures(graph: PoseGraph, fraction: float, seed: int = 0,
                       extent: float = 5.0, avoid_linked: bool = False
                       ) -> tuple[PoseGraph, np.ndarray]:
    """Return a copy of a graph with random wrong loop closures added, and their mask.

    ``round(fraction * L)`` closures are added, ``L`` the graph's loop-closure count (at least
    one), between random pose pairs more than one index apart, with measurements drawn
    uniformly (translations in ``[-extent, extent]``, any rotation) and the information of the
    graph's first loop closure (identity when it has none), like a front-end's false matches.
    ``avoid_linked``: never on a pose pair an edge of ``graph`` links already (so that a kept
    pair tells which closure was kept).
    """
    rng = np.random.default_rng(seed)
    loops = graph.edge_kind == EdgeKind.LOOP_CLOSURE
    count = max(int(round(fraction * np.count_nonzero(loops))), 1)
    i = rng.integers(0, graph.num_poses, 4 * count + 8)
    j = rng.integers(0, graph.num_poses, 4 * count + 8)
    keep = np.abs(i - j) > 1
    if avoid_linked:
        n = graph.num_poses
        linked = np.minimum(graph.edge_i, graph.edge_j) * n + np.maximum(graph.edge_i,
                                                                          graph.edge_j)
        keep &= ~np.isin(np.minimum(i, j) * n + np.maximum(i, j), linked)
    i, j = i[keep][:count], j[keep][:count]
    count = i.shape[0]
    if graph.dim == 2:
        z = np.column_stack([rng.uniform(-extent, extent, (count, 2)),
                             rng.uniform(-np.pi, np.pi, count)])
    else:
        z = np.concatenate([rng.uniform(-extent, extent, (count, 3)),
                            se3.normalize_quat(rng.normal(size=(count, 4)))], 1)
    info = graph.information[loops][0] if loops.any() else np.eye(graph.tangent_size)
    out = graph.copy()
    out.add_edges(i, j, z, np.broadcast_to(info, (count,) + info.shape), EdgeKind.LOOP_CLOSURE)
    wrong = np.zeros(out.num_edges, bool)
    wrong[graph.num_edges:] = True
    return out, wrong
