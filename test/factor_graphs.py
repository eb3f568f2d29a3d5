"""Simulated factor graphs for the landmark and prior tests: a noisy drive, points, priors."""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.point_factors import observation_estimate, observation_terms


def group_of(dim: int):  # noqa: ANN202
    return se2 if dim == 2 else se3


def _random_offsets(rng: np.random.Generator, k: int) -> np.ndarray:
    q = rng.normal(size=(k, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.column_stack([0.3 * rng.normal(size=(k, 3)), q])


def make_graph(dim: int, seed: int = 0, priors: bool = True, poses: int = 25,
               points: int = 8) -> FactorGraph:
    """A noisy drive with point observations and (optionally) pose and position priors."""
    rng = np.random.default_rng(seed)
    group = group_of(dim)
    d = 3 if dim == 2 else 6
    step = (np.array([1.0, 0.0, 0.2]) if dim == 2
            else np.concatenate([[1.0, 0.0, 0.1],
                                 se3.from_rotation_vector(np.array([0.02, 0.05, 0.2]))]))
    truth = np.tile(group.identity(), (poses, 1))
    for k in range(1, poses):
        truth[k] = group.compose(truth[k - 1], step)
    odo = group.between(truth[:-1], truth[1:])
    odo = group.retract(odo, 0.02 * rng.normal(size=(poses - 1, d)))
    init = np.tile(group.identity(), (poses, 1))
    for k in range(1, poses):
        init[k] = group.compose(init[k - 1], odo[k - 1])
    pg = PoseGraph(dim)
    pg.add_poses(init)
    pg.add_edges(np.arange(poses - 1), np.arange(1, poses), odo,
                 np.tile(np.eye(d) * 100.0, (poses - 1, 1, 1)))
    graph = FactorGraph(pg)
    lm = rng.uniform(-3, 8, (points, dim))
    k = 6 * points
    pose, point = rng.integers(0, poses, k), np.arange(k) % points
    offset = _random_offsets(rng, k) if dim == 3 else None
    off = offset if offset is not None else np.tile([0, 0, 0, 0, 0, 0, 1.0], (k, 1))
    z = observation_terms(dim, truth, lm, pose, point, np.zeros((k, dim)), off, False)[0]
    z += 0.05 * rng.normal(size=z.shape)
    graph.add_points(observation_estimate(dim, init, pose[:points], z[:points], off[:points]))
    graph.add_observations(pose, point, z, np.tile(np.eye(dim) * 50.0, (k, 1, 1)), offset)
    if priors:
        at = np.arange(0, poses, 6)
        p_off = _random_offsets(rng, at.size) if dim == 3 else None
        meas = truth[at] if dim == 2 else se3.compose(truth[at], p_off)
        graph.add_pose_priors(at, group.retract(meas, 0.05 * rng.normal(size=(at.size, d))),
                              np.tile(np.eye(d) * 10.0, (at.size, 1, 1)), p_off)
        at = np.arange(3, poses, 5)
        graph.add_position_priors(at, truth[at, :dim] + rng.normal(size=(at.size, dim)),
                                  np.tile(np.eye(dim), (at.size, 1, 1)))
    return graph
