"""From validated ROS inputs to graph quantities: internal poses, covariance blocks, information.

Both input paths (odometry in :mod:`.odometry.intake`, loop closures in :mod:`.closures.book`)
run the same checks of :mod:`graph_slam_backend.validation` through :func:`checked_covariance`,
and a covariance becomes an information matrix once, when its edge is made
(:func:`edge_information`, :func:`~graph_slam_backend.noise.information.covariance_to_information`;
the keyframe store's pending edges in one batch by their :class:`CovarianceRules`).

Variances above ``max_variance`` (ROS "unused axis" values such as 1e10) are lowered to it,
keeping the correlations, before a covariance is compounded or re-anchored.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_slam_backend.backend.counters import LOG, Counters
from graph_slam_backend.geometry import se2
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.noise.information import (
    CovarianceLimits,
    InvalidCovarianceError,
    cleared_information,
    covariance_to_information,
    embed_2d,
)
from graph_slam_backend.noise.propagation import stddev_covariance
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.validation.covariance import (
    clamp_large_variances,
    covariance_block,
    covariance_problem,
    covariance_problem_3x3,
)
from graph_slam_backend.validation.reasons import Reason

__all__ = [
    "INTERNAL_POSE",
    "CovarianceRules",
    "checked_covariance",
    "covariance_message",
    "edge_information",
]


def _internal_pose_2d(raw: list[float]) -> np.ndarray:
    """``(x, y, yaw)`` of a validated ROS pose (plain floats), yaw in ``[-pi, pi)``."""
    x, y, _, qx, qy, qz, qw = raw
    return np.array([x, y, se2.yaw_of_quaternion(qx, qy, qz, qw)])


def _internal_pose_3d(raw: list[float]) -> np.ndarray:
    """``(x, y, z, qx, qy, qz, qw)`` of a validated ROS pose with a normalized quaternion."""
    x, y, z, qx, qy, qz, qw = raw
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    return np.array([x, y, z, qx / n, qy / n, qz / n, qw / n])


#: Internal pose of a validated ROS pose (the 7 plain floats of
#: :func:`~graph_slam_backend.validation.pose.check_pose7`), by dimension.
INTERNAL_POSE: dict[int, Callable[[list[float]], np.ndarray]] = {
    2: _internal_pose_2d,
    3: _internal_pose_3d,
}


def _check_block_2d(block: np.ndarray, max_variance: float) -> tuple[np.ndarray, str | None]:
    """Problem of a 3x3 block in plain floats (the per-message path), large variances lowered."""
    m = block.tolist()
    problem = covariance_problem_3x3(m)
    if problem is None and max(m[0][0], m[1][1], m[2][2]) > max_variance:
        block = clamp_large_variances(block, max_variance)
    return block, problem


def _check_block_3d(block: np.ndarray, max_variance: float) -> tuple[np.ndarray, str | None]:
    """Problem of a 6x6 block, large variances lowered."""
    problem = covariance_problem(block)
    if problem is None and float(block.diagonal().max()) > max_variance:
        block = clamp_large_variances(block, max_variance)
    return block, problem


_CHECK_BLOCK = {2: _check_block_2d, 3: _check_block_3d}


def checked_covariance(
    cov6: Any, dim: int, max_variance: float
) -> tuple[np.ndarray | None, str | None]:
    """Validate the block of a ROS covariance that a dimension uses.

    Parameters
    ----------
    cov6
        ROS 6x6 (or flat 36) covariance; ``None`` = unknown (as all-zero).
    dim
        2 (block over ``(x, y, yaw)``) or 3 (the whole matrix).
    max_variance
        Variances above it are lowered to it, keeping the correlations.

    Returns
    -------
    tuple
        ``(block, None)`` for a usable covariance, else ``(None, reason)``: ``'bad_shape'``
        or the reason :func:`~graph_slam_backend.validation.covariance.covariance_problem`
        gives (``'all_zero'`` for ``None``), so that the caller applies its own policy to
        unknown covariances.
    """
    if cov6 is None:
        return None, Reason.ALL_ZERO
    block = covariance_block(cov6, dim)
    if block is None:
        return None, Reason.BAD_SHAPE
    block, problem = _CHECK_BLOCK[dim](block, max_variance)
    if problem is not None:
        return None, problem
    return block, None


def covariance_message(reason: str) -> str:
    """Log text of a covariance rejection."""
    if reason == Reason.BAD_SHAPE:
        return "covariance: expected 36 values"
    return f"covariance is {reason}"


def edge_information(
    cov: np.ndarray, dim: int, limits: CovarianceLimits, field: str
) -> np.ndarray:
    """Information (g2o parameterization) of a body-frame ROS-ordered covariance block.

    Raises
    ------
    InvalidCovarianceError
        From :func:`~graph_slam_backend.noise.information.covariance_to_information`.
    """
    cov6 = embed_2d(cov) if dim == 2 else cov
    return covariance_to_information(cov6, f"{dim}d", limits, field)


@dataclass(frozen=True)
class CovarianceRules:
    """How the covariances of pending edges become information.

    ``limits``: the variance bounds of every input covariance; ``odometry_default``: the
    ``odometry_stddev`` covariance, whose information an odometry edge gets when its
    interval covariance is unusable (counted ``odometry_default_covariance``, warned).
    """

    limits: CovarianceLimits
    odometry_default: np.ndarray

    @classmethod
    def from_config(cls, config: BackendConfig) -> CovarianceRules:
        """Return the rules of ``config``: its variance bounds and ``odometry_stddev``."""
        return cls(CovarianceLimits(config.min_variance, config.max_variance),
                   stddev_covariance(config.odometry_stddev, config.dim))

    def information(self, covariances: Sequence[np.ndarray], kinds: Sequence[int], dim: int,
                    counters: Counters) -> list[np.ndarray]:
        """Return the information of each edge's covariance (``kinds``: its ``EdgeKind``).

        In one batch (:func:`~graph_slam_backend.noise.information.cleared_information`);
        a row the batch does not clear is converted on its own (:meth:`information_of`).
        """
        infos, converted = cleared_information(np.array(covariances), dim, self.limits)
        return [info if ok else self.information_of(cov, kind, dim, counters)
                for cov, kind, info, ok in zip(covariances, kinds, infos, converted.tolist(),
                                               strict=True)]

    def information_of(self, cov: np.ndarray, kind: int, dim: int,
                       counters: Counters) -> np.ndarray:
        """Return the information of one edge's covariance.

        An odometry interval covariance that is unusable gives the ``odometry_stddev``
        information (counted, warned); a closure's was checked definite when it was added.
        """
        if kind != EdgeKind.ODOMETRY:
            return edge_information(cov, dim, self.limits, "loop closure covariance")
        try:
            return edge_information(cov, dim, self.limits, "odometry interval covariance")
        except InvalidCovarianceError as exc:
            counters.count("odometry_default_covariance")
            LOG.warning("odometry edge covariance unusable (%s): using odometry_stddev", exc)
            return edge_information(self.odometry_default, dim, self.limits, "odometry_stddev")
