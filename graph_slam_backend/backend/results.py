"""What the back-end reports: the outcome of each input, its outputs, optimization results.

Statuses are :class:`enum.StrEnum` members, so they compare equal to (and print, format and
serialize to JSON as) their strings: ``outcome.status == "accepted"`` keeps working.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, NamedTuple

import numpy as np

from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.optimizer import SolverConfig

__all__ = [
    "ACCEPTED_STATUSES",
    "ClosureOutcome",
    "ClosureStatus",
    "CorrectedPose",
    "GraphSegments",
    "OdometryOutcome",
    "OptimizationSnapshot",
    "OptimizationStatus",
    "OptimizationSummary",
]


class ClosureStatus(StrEnum):
    """What happened to a loop closure (:attr:`ClosureOutcome.status`)."""

    ACCEPTED = "accepted"
    QUEUED = "queued"  # waits for the odometry to cover its newer stamp
    REJECTED = "rejected"


class OptimizationStatus(StrEnum):
    """Solver statuses the back-end accepts, and why it refuses a result otherwise."""

    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    STOPPED = "stopped"
    FAILED = "failed"
    INVALID = "invalid"
    DIVERGED = "diverged"
    INCONSISTENT = "inconsistent"
    STALE = "stale"


#: Solver statuses whose poses may replace the estimate.
ACCEPTED_STATUSES = frozenset(
    {OptimizationStatus.CONVERGED, OptimizationStatus.MAX_ITERATIONS, OptimizationStatus.STOPPED}
)


@dataclass
class OdometryOutcome:
    """What :meth:`Backend.add_odometry` did with a message.

    Attributes
    ----------
    accepted
        False if the message was rejected (then nothing changed).
    reason
        Rejection reason (also the counter suffix ``odometry_rejected_<reason>``).
    keyframe
        Index of the keyframe this message created, if any.
    closures_added
        Waiting loop closures that this message's stamp let through (accepted ones).
    detail
        Finer cause of an ``invalid_pose`` rejection: ``'non_finite'``,
        ``'zero_quaternion'`` (zero or denormal), ``'non_unit_quaternion'``,
        ``'translation_too_large'``, ``'bad_shape'`` or ``'not_numeric'``.
    """

    accepted: bool
    reason: str | None = None
    keyframe: int | None = None
    closures_added: int = 0
    detail: str | None = None


@dataclass
class ClosureOutcome:
    """What :meth:`Backend.add_loop_closure` did with a closure.

    Attributes
    ----------
    status
        ``'accepted'``, ``'queued'`` (waits for odometry) or ``'rejected'``
        (a :class:`ClosureStatus`).
    reason
        Rejection reason (counter ``closures_rejected_<reason>``).
    edge
        Edge index in :attr:`Backend.graph` when accepted.
    keyframes
        ``(k, l)`` keyframe indices the closure was (or would have been) attached to.
    detail
        Finer cause of an ``invalid_pose`` rejection (as :attr:`OdometryOutcome.detail`).
    """

    status: str
    reason: str | None = None
    edge: int | None = None
    keyframes: tuple[int, int] | None = None
    detail: str | None = None

    @property
    def accepted(self) -> bool:
        """Whether the closure is in the graph."""
        return self.status == ClosureStatus.ACCEPTED


class CorrectedPose(NamedTuple):
    """Latest odometry pose mapped into the map frame.

    ``pose`` is ``(x, y, z, qx, qy, qz, qw)`` in both modes; ``covariance`` is the ROS 6x6
    over ``(x, y, z, rot_x, rot_y, rot_z)`` along the map axes.
    """

    stamp_ns: int
    pose: np.ndarray
    covariance: np.ndarray


@dataclass
class GraphSegments:
    """Geometry for visualization markers, all in the map frame with 3 coordinates.

    Attributes
    ----------
    positions
        Keyframe positions, ``(N, 3)`` (2D: ``z = 0``).
    odometry
        Odometry edges as segments, ``(M, 2, 3)``.
    loops
        Loop closure edges, ``(L, 2, 3)``.
    rejected
        Recent rejected closures between the keyframes they would have linked, ``(R, 2, 3)``.
    """

    positions: np.ndarray
    odometry: np.ndarray
    loops: np.ndarray
    rejected: np.ndarray


@dataclass
class OptimizationSnapshot:
    """What an optimization needs, copied from the back-end (see ``prepare_optimization``).

    Attributes
    ----------
    graph
        An independent copy of the pose graph (warm start = its poses).
    solver_config
        Solver settings from the back-end configuration.
    num_keyframes
        Keyframes in the copy; later ones are re-based when the result is applied.
    version
        The back-end's graph version at the copy.
    generation
        Changes on :meth:`Backend.reset` / load; stale results are discarded.
    new_closures
        Loop closure edges added since the last accepted optimization: the consistency
        gate checks them (see :mod:`graph_slam_backend.solver.consistency`).
    max_error
        The gate's threshold (``loop_closure_max_error``; 0 = no gate).
    verify
        The gate's second test (``loop_closure_verify``).
    incremental
        With the incremental optimizer: the
        :class:`~graph_slam_backend.backend.optimization.smoother_link.IncrementalJob` to run
        instead
        of a batch optimization of ``graph``.
    tick
        A timer optimization on new data, with the per-tick limits (``tick_max_iterations``,
        ``optimization_time_budget``); unless it converges, the next one refines it.
    """

    graph: PoseGraph
    solver_config: SolverConfig
    num_keyframes: int
    version: int
    generation: int
    new_closures: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.int64)
    )
    max_error: float = 0.0
    verify: bool = False
    tick: bool = False
    incremental: Any = None


@dataclass
class OptimizationSummary:
    """Outcome of applying an optimization result.

    Attributes
    ----------
    accepted
        Whether the poses were taken.
    status
        Solver status (``'converged'``, ``'max_iterations'``, ``'stopped'``) when accepted.
        Otherwise why not (an :class:`OptimizationStatus`): ``'failed'`` (the solver
        failed: singular or indefinite system, non-finite step, exception), ``'invalid'``
        (non-finite or malformed poses, non-finite chi2), ``'diverged'`` (chi2 rose),
        ``'inconsistent'`` (the result contradicts new loop closures, which were removed;
        the next optimization runs without them) or ``'stale'`` (the back-end changed
        meanwhile).
    keyframes, edges
        Size of the optimized graph.
    iterations
        Solver iterations.
    chi2_initial, chi2_final
        chi2 before and after.
    time_ms
        Solver wall time (ms).
    rebased
        Keyframes added after the snapshot and re-based onto the new estimate.
    message
        Solver message, or why the result was not applied.
    closures_rejected
        New loop closures removed by the consistency gate.
    """

    accepted: bool
    status: str
    keyframes: int
    edges: int
    iterations: int
    chi2_initial: float
    chi2_final: float
    time_ms: float
    rebased: int = 0
    message: str = ""
    closures_rejected: int = 0
