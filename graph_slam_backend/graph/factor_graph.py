"""A graph of several variable kinds: the pose graph, points (landmarks) and their factors.

Batch-first as the pose graph is: a variable kind is one array (the poses of the
:class:`~graph_slam_backend.graph.pose_graph.PoseGraph`, the points ``(L, dim)``), and a
factor kind is a stack of arrays, one row per factor. Pose-pose edges stay in the pose graph
(the optimizer's fast path); the other kinds are:

* :class:`PointObservations`: a point measured in the sensor frame of a pose (g2o
  ``EDGE_SE2_XY``; ``EDGE_SE3_TRACKXYZ`` with its ``PARAMS_SE3OFFSET`` sensor offset),
  error ``e = (X P)^-1 l - z`` (``P`` the sensor pose in the body frame, identity in 2D).
* ``bearing_ranges`` (2D, a :class:`PointObservations` stack): the bearing and range of a
  point from a pose (GTSAM's ``BR`` lines), error ``(wrap(atan2(y) - b), |y| - r)`` with
  ``y = X^-1 l`` (GTSAM's ``BearingRangeFactor<Pose2, Point2>``).
* :class:`PosePriors`: a full pose prior (g2o ``EDGE_PRIOR_SE2``, ``EDGE_SE3_PRIOR`` with an
  offset), error ``t2v(Z^-1 X P)`` as the pose-pose edges' (translation first; 3D the vector
  part of the error quaternion, ``w >= 0``).
* :class:`PositionPriors`: the position of a pose (g2o ``EDGE_PRIOR_SE2_XY``,
  ``EDGE_SE3_XYZ_PRIOR``; the GPS case), error ``t - z``. g2o reads a parameter id for the 3D
  one but does not use its offset in the error; so is it here (kept for writing back).

Indices are internal (poses ``0..N-1`` as in the pose graph, points ``0..L-1``); the
external ids are ``poses.vertex_ids`` and :attr:`FactorGraph.point_ids`. Offsets are 3D poses
``(x, y, z, qx, qy, qz, qw)``, one row per factor (the parameter's value), with the g2o
parameter id beside it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from graph_slam_backend.geometry.conventions import POSE_SIZE, TANGENT_SIZE
from graph_slam_backend.graph.pose_graph import GraphError, PoseGraph

IDENTITY_OFFSET = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def _offsets(count: int, offset: np.ndarray | None) -> np.ndarray:
    """Return ``(count, 7)`` offsets, identity when none is given."""
    if offset is None:
        return np.tile(IDENTITY_OFFSET, (count, 1))
    return np.asarray(offset, float).reshape(count, 7)


def _param_ids(count: int, param_id: np.ndarray | None) -> np.ndarray:
    return (np.zeros(count, np.int64) if param_id is None
            else np.asarray(param_id, np.int64).reshape(count))


@dataclass
class PoseFactorRows:
    """A factor kind on poses, one row per factor: ``pose`` is the pose each row is on."""

    pose: np.ndarray

    @property
    def count(self) -> int:
        """Number of factors (rows)."""
        return int(self.pose.shape[0])


@dataclass
class PointObservations(PoseFactorRows):
    """Points measured in the sensor frame of poses, one row per observation."""

    point: np.ndarray
    measurement: np.ndarray
    information: np.ndarray
    offset: np.ndarray
    param_id: np.ndarray


@dataclass
class PosePriors(PoseFactorRows):
    """Priors on whole poses, one row per prior."""

    measurement: np.ndarray
    information: np.ndarray
    offset: np.ndarray
    param_id: np.ndarray


@dataclass
class PositionPriors(PoseFactorRows):
    """Priors on the position of poses, one row per prior."""

    measurement: np.ndarray
    information: np.ndarray
    param_id: np.ndarray


def _empty_observations(dim: int) -> PointObservations:
    return PointObservations(np.zeros(0, np.int64), np.zeros(0, np.int64),
                             np.zeros((0, dim)), np.zeros((0, dim, dim)),
                             np.zeros((0, 7)), np.zeros(0, np.int64))


def _empty_pose_priors(dim: int) -> PosePriors:
    d = TANGENT_SIZE[dim]
    return PosePriors(np.zeros(0, np.int64), np.zeros((0, POSE_SIZE[dim])),
                      np.zeros((0, d, d)), np.zeros((0, 7)), np.zeros(0, np.int64))


def _empty_position_priors(dim: int) -> PositionPriors:
    return PositionPriors(np.zeros(0, np.int64), np.zeros((0, dim)), np.zeros((0, dim, dim)),
                          np.zeros(0, np.int64))


@dataclass
class FactorGraph:
    """Poses and pose-pose edges (:attr:`poses`), points, and the other factor kinds.

    Attributes
    ----------
    poses : PoseGraph
        The pose variables and the pose-pose edges.
    points : np.ndarray
        Point estimates, ``(L, dim)``.
    point_ids : np.ndarray
        External id of every point, ``(L,)``.
    observations, pose_priors, position_priors
        The factor kinds beside the pose-pose edges.
    offsets : dict
        ``PARAMS_SE3OFFSET`` values by parameter id (3D; written back as read).

    """

    poses: PoseGraph
    points: np.ndarray = None  # type: ignore[assignment]
    point_ids: np.ndarray = None  # type: ignore[assignment]
    observations: PointObservations = None  # type: ignore[assignment]
    bearing_ranges: PointObservations = None  # type: ignore[assignment]
    pose_priors: PosePriors = None  # type: ignore[assignment]
    position_priors: PositionPriors = None  # type: ignore[assignment]
    offsets: dict[int, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Fill the kinds that were not given with empty stacks."""
        dim = self.poses.dim
        if self.points is None:
            self.points = np.zeros((0, dim))
        if self.point_ids is None:
            self.point_ids = np.arange(self.points.shape[0], dtype=np.int64)
        self.observations = self.observations or _empty_observations(dim)
        self.bearing_ranges = self.bearing_ranges or _empty_observations(dim)
        self.pose_priors = self.pose_priors or _empty_pose_priors(dim)
        self.position_priors = self.position_priors or _empty_position_priors(dim)

    @property
    def dim(self) -> int:
        """2 or 3."""
        return self.poses.dim

    @property
    def num_points(self) -> int:
        """Number of point variables."""
        return int(self.points.shape[0])

    @property
    def num_factors(self) -> int:
        """Factors of every kind, pose-pose edges included."""
        return (self.poses.num_edges + self.observations.count + self.bearing_ranges.count
                + self.pose_priors.count + self.position_priors.count)

    @property
    def has_absolute_factors(self) -> bool:
        """Whether some factor ties a pose to the world frame (a prior)."""
        return bool(self.pose_priors.count or self.position_priors.count)

    @property
    def pose_only(self) -> bool:
        """Whether the graph is a plain pose graph (no points, no other factor kinds)."""
        return not (self.num_points or self.observations.count or self.bearing_ranges.count
                    or self.pose_priors.count or self.position_priors.count)

    def add_observations(self, pose: np.ndarray, point: np.ndarray, measurement: np.ndarray,
                         information: np.ndarray, offset: np.ndarray | None = None,
                         param_id: np.ndarray | None = None) -> None:
        """Append point observations (internal indices)."""
        pose, point = np.asarray(pose, np.int64).reshape(-1), np.asarray(point, np.int64)
        k, dim = pose.shape[0], self.dim
        self._check_poses(pose)
        if point.shape != (k,) or (k and (point.min() < 0 or point.max() >= self.num_points)):
            raise GraphError("an observation refers to an unknown point")
        new = PointObservations(pose, point, np.asarray(measurement, float).reshape(k, dim),
                                np.asarray(information, float).reshape(k, dim, dim),
                                _offsets(k, offset), _param_ids(k, param_id))
        self.observations = _concat(self.observations, new)

    def add_bearing_ranges(self, pose: np.ndarray, point: np.ndarray,
                           measurement: np.ndarray, information: np.ndarray) -> None:
        """Append 2D bearing-range observations ``(bearing, range)`` (internal indices)."""
        if self.dim != 2:
            raise GraphError("bearing-range observations are 2D")
        pose, point = np.asarray(pose, np.int64).reshape(-1), np.asarray(point, np.int64)
        k = pose.shape[0]
        self._check_poses(pose)
        if point.shape != (k,) or (k and (point.min() < 0 or point.max() >= self.num_points)):
            raise GraphError("an observation refers to an unknown point")
        new = PointObservations(pose, point, np.asarray(measurement, float).reshape(k, 2),
                                np.asarray(information, float).reshape(k, 2, 2),
                                _offsets(k, None), _param_ids(k, None))
        self.bearing_ranges = _concat(self.bearing_ranges, new)

    def add_pose_priors(self, pose: np.ndarray, measurement: np.ndarray,
                        information: np.ndarray, offset: np.ndarray | None = None,
                        param_id: np.ndarray | None = None) -> None:
        """Append full pose priors (internal pose indices)."""
        pose = np.asarray(pose, np.int64).reshape(-1)
        k, d = pose.shape[0], TANGENT_SIZE[self.dim]
        self._check_poses(pose)
        new = PosePriors(pose, np.asarray(measurement, float).reshape(k, POSE_SIZE[self.dim]),
                         np.asarray(information, float).reshape(k, d, d), _offsets(k, offset),
                         _param_ids(k, param_id))
        self.pose_priors = _concat(self.pose_priors, new)

    def add_position_priors(self, pose: np.ndarray, measurement: np.ndarray,
                            information: np.ndarray, param_id: np.ndarray | None = None
                            ) -> None:
        """Append position priors (internal pose indices)."""
        pose = np.asarray(pose, np.int64).reshape(-1)
        k, dim = pose.shape[0], self.dim
        self._check_poses(pose)
        new = PositionPriors(pose, np.asarray(measurement, float).reshape(k, dim),
                             np.asarray(information, float).reshape(k, dim, dim),
                             _param_ids(k, param_id))
        self.position_priors = _concat(self.position_priors, new)

    def add_points(self, points: np.ndarray, point_ids: np.ndarray | None = None) -> np.ndarray:
        """Append points; return their internal indices."""
        points = np.asarray(points, float).reshape(-1, self.dim)
        start = self.num_points
        ids = (np.arange(start, start + points.shape[0], dtype=np.int64) if point_ids is None
               else np.asarray(point_ids, np.int64).reshape(-1))
        if np.unique(np.concatenate([self.point_ids, ids])).shape[0] != start + ids.shape[0]:
            raise GraphError("a point id is given twice")
        self.points = np.concatenate([self.points, points])
        self.point_ids = np.concatenate([self.point_ids, ids])
        return np.arange(start, self.num_points)

    def _check_poses(self, pose: np.ndarray) -> None:
        if pose.size and (pose.min() < 0 or pose.max() >= self.poses.num_poses):
            raise GraphError("a factor refers to an unknown pose")

    def without(self, loop_closures: np.ndarray | None = None,
                pose_priors: np.ndarray | None = None,
                position_priors: np.ndarray | None = None) -> FactorGraph:
        """Return a copy without the given pose-pose edges and priors (indices)."""
        graph = self.poses.copy()
        if loop_closures is not None and len(loop_closures):
            graph.remove_edges(np.asarray(loop_closures, np.int64))
        kinds = {}
        for name, drop in (("pose_priors", pose_priors), ("position_priors", position_priors)):
            kind = getattr(self, name)
            keep = np.ones(kind.count, bool)
            if drop is not None:
                keep[np.asarray(drop, np.int64)] = False
            kinds[name] = _rows(kind, keep)
        return replace(self, poses=graph, points=self.points.copy(), **kinds)

    def with_estimate(self, poses: np.ndarray, points: np.ndarray | None = None) -> FactorGraph:
        """Return a copy holding another estimate (factors shared, not copied)."""
        graph = self.poses.copy()
        graph.set_poses(poses)
        return replace(self, poses=graph,
                       points=self.points.copy() if points is None else np.asarray(points))


def _rows(kind, keep: np.ndarray):  # noqa: ANN001, ANN202 - any of the factor kinds
    """Return the rows of a factor kind where ``keep`` holds."""
    return type(kind)(*(getattr(kind, f)[keep] for f in kind.__dataclass_fields__))


def _concat(old, new):  # noqa: ANN001, ANN202 - any of the factor kinds
    """Return the rows of ``old`` followed by those of ``new`` (one dataclass kind)."""
    return type(old)(*(np.concatenate([getattr(old, f), getattr(new, f)])
                       for f in old.__dataclass_fields__))
