"""Simulated position fixes (GPS) on a simulated drive: noisy, a few of them far off.

A fix every ``every`` poses measures the pose's position in the world frame (the frame of
the ground truth) with its own standard deviation, drawn uniformly from ``sigma_range``
(its information ``I / sigma^2``); a fraction ``outlier_fraction`` of the fixes is moved a
further ``outlier_range`` metres in a random direction (multipath, a wrong satellite
solution) with the information of a good fix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.graph.pose_graph import PoseGraph


@dataclass(frozen=True)
class FixConfig:
    """Settings of :func:`add_position_fixes`."""

    every: int = 5
    sigma_range: tuple[float, float] = (1.0, 3.0)
    outlier_fraction: float = 0.05
    outlier_range: tuple[float, float] = (20.0, 50.0)
    seed: int = 0


def add_position_fixes(graph: PoseGraph, truth: np.ndarray, config: FixConfig | None = None
                       ) -> tuple[FactorGraph, np.ndarray]:
    """Return the graph with position fixes as a factor graph, and which fixes are wrong."""
    cfg = config or FixConfig()
    rng = np.random.default_rng(cfg.seed)
    dim = graph.dim
    at = np.arange(0, graph.num_poses, cfg.every)
    sigma = rng.uniform(*cfg.sigma_range, at.size)
    fixes = truth[at, :dim] + sigma[:, None] * rng.standard_normal((at.size, dim))
    wrong = rng.random(at.size) < cfg.outlier_fraction
    direction = rng.standard_normal((at.size, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    fixes[wrong] += (rng.uniform(*cfg.outlier_range, at.size)[:, None] * direction)[wrong]
    out = FactorGraph(graph.copy())
    out.add_position_priors(at, fixes, np.eye(dim) / sigma[:, None, None] ** 2)
    return out, wrong


def world_ate(poses: np.ndarray, truth: np.ndarray, dim: int) -> float:
    """Return the position RMSE against the truth in the world frame, without alignment."""
    return float(np.sqrt(np.mean(np.sum((poses[:, :dim] - truth[:, :dim]) ** 2, axis=1))))
