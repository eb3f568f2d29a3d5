"""The ROS-free back-end: it grows the pose graph from odometry and loop closures.

The public surface is re-exported here (``from graph_slam_backend.backend import Backend``):
the :class:`Backend` facade, the configuration it takes (:class:`BackendConfig`, defined in
:mod:`graph_slam_backend.params`) and the result types its methods return.  The rooms below
are its parts: ``odometry/`` (the intake), ``closures/`` (the loop-closure book),
``optimization/`` (the cycle); beside them the keyframe store, the odometry history, the
measurements, the published quantities, save/load and the result types.
"""

from graph_slam_backend.backend.facade import Backend, run_optimization
from graph_slam_backend.backend.results import (
    ACCEPTED_STATUSES,
    ClosureOutcome,
    ClosureStatus,
    CorrectedPose,
    GraphSegments,
    OdometryOutcome,
    OptimizationSnapshot,
    OptimizationStatus,
    OptimizationSummary,
)
from graph_slam_backend.params.config import BackendConfig, ConfigError
from graph_slam_backend.solver.optimizer import OptimizationResult

__all__ = [
    "ACCEPTED_STATUSES",
    "Backend",
    "BackendConfig",
    "ClosureOutcome",
    "ClosureStatus",
    "ConfigError",
    "CorrectedPose",
    "GraphSegments",
    "OdometryOutcome",
    "OptimizationResult",
    "OptimizationSnapshot",
    "OptimizationStatus",
    "OptimizationSummary",
    "run_optimization",
]
