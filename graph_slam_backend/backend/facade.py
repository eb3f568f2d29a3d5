"""The graph SLAM back-end: odometry and loop closures in, an optimized pose graph out.

ROS-free (numpy only): the same :class:`Backend` serves the live rclpy node and offline bag
replay.  Inputs and outputs are numpy arrays and integer nanosecond stamps.

Data flow
---------
* :meth:`Backend.add_odometry` takes the pose of ``base_frame`` in ``odom_frame`` (as a
  front-end accumulates it) with its ROS 6x6 covariance.  A keyframe (graph pose) is made
  when the :class:`~graph_slam_backend.backend.keyframes.KeyframePolicy` says so; it starts at the
  latest optimized pose composed with the odometry since the previous keyframe and is
  linked to it by an odometry edge whose measurement is ``between(O_prev, O_now)`` and whose
  information comes from the interval covariance (see :mod:`graph_slam_backend.backend.keyframes`
  for the three ``odometry_covariance`` modes and their formulas).
* :meth:`Backend.add_loop_closure` takes ``Z``, the pose of the robot at ``t_j`` (newer)
  in the robot frame at ``t_i`` (older).  It is re-expressed between the keyframes ``k``,
  ``l`` nearest to ``t_i`` and ``t_j`` through the recorded odometry (treated as exact):

      Z_kl = inv(O_k) O(t_i) * Z * inv(O(t_j)) O_l

  where ``O(t)`` is the odometry pose at ``t`` (interpolated between the bracketing
  messages, see :mod:`graph_slam_backend.backend.odometry_history`; exact at a message stamp, and a
  keyframe's own stamp is always exact even after the history dropped it).  With
  ``B = inv(O(t_j)) O_l`` and ``Z_kl = A Z B``, a right perturbation of ``Z`` becomes
  ``Ad(B^-1)`` times itself on ``Z_kl``, so ``C_kl = Ad(B^-1) C Ad(B^-1)^T``.
* Optimization is split for threads: :meth:`Backend.prepare_optimization` (cheap copy, under
  the caller's lock), :func:`run_optimization` (pure, no shared state),
  :meth:`Backend.apply_optimization` (under the lock again).  :meth:`Backend.optimize_now`
  runs all three.

Covariance frames
-----------------
* ``odometry_covariance: delta``: the message covariance is that of the motion since the
  previous message, in the body frame (right perturbation).
* ``absolute`` odometry covariances and loop closure covariances are ROS pose covariances,
  i.e. along the axes of the message's header frame (odom frame; robot frame at ``t_i``).
  They are rotated into the body frame (``diag(R^T, R^T) C diag(R, R)``) before use.
* Published covariances (:meth:`Backend.corrected_pose`) are ROS ordered, along the
  ``map_frame`` axes.

Rejected input (bad stamps, frames, poses or covariances) never changes the graph or the
estimate; each rejection logs a warning naming the reason and increments the counter
``odometry_rejected_<reason>`` / ``closures_rejected_<reason>`` (:attr:`Backend.counters`;
``OdometryOutcome.reason`` / ``ClosureOutcome.reason``, with ``detail`` for pose problems).
Reasons, odometry: ``zero_stamp``, ``negative_stamp``, ``duplicate_stamp``,
``out_of_order``, ``bad_frame``, ``invalid_pose`` (detail ``non_finite``,
``zero_quaternion`` (zero or denormal), ``non_unit_quaternion`` (norm off 1 by more than
1e-2), ``translation_too_large`` (above ``max_translation``), ``bad_shape``), covariance
``bad_shape``, ``non_finite`` (any of the 36 entries, unused 2D axes included),
``not_symmetric``, ``negative_variance``, ``not_positive_semidefinite``, ``all_zero`` (only
with ``unknown_covariance_odometry: reject``; by default the edge gets ``odometry_stddev``,
warned once).  Loop closures: the stamp and pose reasons above, ``stamp_order``,
``duplicate`` (same stamp pair as one in the graph, the queue, or removed by the gate),
``unknown_stamp`` (before the first odometry), ``too_old`` (outside the kept history and
not a keyframe stamp), ``future_stamp`` (more than ``closure_future_seconds`` ahead of the
odometry; nearer ones wait in the queue), ``queue_full``, ``self_loop``, the covariance
reasons of :func:`~graph_slam_backend.noise.information.covariance_to_information`
(``all_zero`` by default) and ``inconsistent`` (the consistency gate).  Variances above
``max_variance`` (ROS "unused axis" values such as 1e10) are lowered to it, keeping the
correlations, before a covariance is compounded or re-anchored.

Robustness
----------
* Robust kernels per edge kind (``loop_closure_kernel``, ``odometry_kernel``) go into
  :meth:`Backend.solver_config`.
* Consistency gate (``loop_closure_max_error``, :mod:`graph_slam_backend.solver.consistency`):
  :func:`run_optimization` removes new closures whose Mahalanobis distance after the
  optimization exceeds the threshold and re-optimizes without them from the pre-run
  estimate; :meth:`Backend.apply_optimization` takes them out of the graph
  (``closures_rejected_inconsistent``, logged with both stamps, shown in
  :meth:`Backend.graph_segments` as rejected).
* Solver faults never replace the last good estimate (see
  :meth:`Backend.apply_optimization`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from graph_slam_backend.backend.config import BackendConfig
from graph_slam_backend.backend.keyframes import (
    IntervalCovariance,
    KeyframePolicy,
    motion_magnitude,
)
from graph_slam_backend.backend.odometry_history import OdometryHistory, StampOutOfRange
from graph_slam_backend.geometry import group, pose7_to_pose, pose_to_pose7, se2, se3
from graph_slam_backend.graph.growable import GrowableArray
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.io.atomic_file import atomic_write_text, keep_previous
from graph_slam_backend.noise.information import (
    CovarianceLimits,
    InvalidCovarianceError,
    covariance_to_information,
    embed_2d,
    g2o_to_ros_covariance,
)
from graph_slam_backend.noise.propagation import (
    body_to_parent_covariance,
    parent_to_body_covariance,
    propagate_covariance,
    stddev_covariance,
)
from graph_slam_backend.solver.consistency import edge_distances, gated_optimize
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.optimizer import OptimizationResult, SolverConfig
from graph_slam_backend.validation.covariance import (
    clamp_large_variances,
    covariance_block,
    covariance_problem,
    covariance_problem_3x3,
)
from graph_slam_backend.validation.pose import check_pose7, stamp_reason

__all__ = [
    "Backend",
    "ClosureOutcome",
    "CorrectedPose",
    "GraphSegments",
    "OdometryOutcome",
    "OptimizationSnapshot",
    "OptimizationSummary",
    "pose7_to_pose",
    "pose_to_pose7",
    "run_optimization",
]

LOG = logging.getLogger(__name__)

SIDECAR_FORMAT = "graph_slam_backend.backend.facade/1"
_MAX_QUAT_NORM_ERROR = 1e-3  # optimized 3D poses must have (nearly) unit quaternions
_DIVERGENCE_RTOL = 1e-6  # an optimization whose chi2 rose by more than this is refused
_ACCEPTED_STATUSES = ("converged", "max_iterations", "stopped")


# --------------------------------------------------------------------------------- results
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
        ``'accepted'``, ``'queued'`` (waits for odometry) or ``'rejected'``.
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
        return self.status == "accepted"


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


@dataclass
class OptimizationSummary:
    """Outcome of applying an optimization result.

    Attributes
    ----------
    accepted
        Whether the poses were taken.
    status
        Solver status (``'converged'``, ``'max_iterations'``, ``'stopped'``) when accepted.
        Otherwise why not: ``'failed'`` (the solver failed: singular or indefinite
        system, non-finite step, exception), ``'invalid'`` (non-finite or malformed
        poses, non-finite chi2), ``'diverged'`` (chi2 rose), ``'inconsistent'`` (the
        result contradicts new loop closures, which were removed; the next optimization
        runs without them) or ``'stale'`` (the back-end changed meanwhile).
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


@dataclass
class _PendingClosure:
    stamp_i: int
    stamp_j: int
    measurement: np.ndarray  # internal pose (p,)
    cov_body: np.ndarray  # (d, d), body frame at t_j, ROS order
    defaulted: bool


# ------------------------------------------------------------------------ pose conversion
# -------------------------------------------------------------------------- the back-end
def _default_counters() -> dict[str, int]:
    names = (
        "odometry_received", "odometry_accepted", "keyframes", "closures_received",
        "closures_accepted", "closures_queued", "closures_dropped_on_reset", "optimizations",
        "optimizations_failed", "odometry_default_covariance", "closures_default_covariance",
        "closures_rejected_inconsistent",
    )
    return dict.fromkeys(names, 0)


class Backend:
    """Keyframing, loop-closure re-anchoring and optimization bookkeeping (ROS-free).

    Not thread-safe by itself: the caller serializes calls (one lock), except
    :func:`run_optimization`, which runs on a snapshot without touching the back-end.

    Parameters
    ----------
    config
        Validated configuration.
    """

    def __init__(self, config: BackendConfig | None = None) -> None:
        self.config = config or BackendConfig()
        self.dim = self.config.dim
        self.pose_size = 3 if self.dim == 2 else 7
        self.tangent_size = 3 if self.dim == 2 else 6
        self._generation = 0
        self._counters = _default_counters()
        self._init_state()

    # ----------------------------------------------------------------- state
    def _init_state(self) -> None:
        cfg = self.config
        self._policy = KeyframePolicy.from_config(cfg)
        self._limits = CovarianceLimits(cfg.min_variance, cfg.max_variance)
        self._default_odometry_cov = stddev_covariance(cfg.odometry_stddev, self.dim)
        self._default_loop_cov = stddev_covariance(cfg.loop_default_stddev, self.dim)
        self._store = PoseGraph(self.dim)
        self._pending_measurements: list[np.ndarray] = []  # keyframes not yet in _store
        self._pending_information: list[np.ndarray] = []
        self._kf_stamps = GrowableArray((), np.int64, 64)
        self._kf_odom = GrowableArray((self.pose_size,), float, 64)
        max_age = cfg.odometry_history_seconds
        self._history = OdometryHistory(
            self.pose_size,
            cfg.odometry_history_size,
            None if math.isinf(max_age) else int(round(max_age * 1e9)),
        )
        self._interval = IntervalCovariance(
            self.dim, cfg.odometry_covariance, self._default_odometry_cov,
            cfg.relative_covariance_floor,
        )
        self._queue: deque[_PendingClosure] = deque()
        self._rejected: deque[tuple[int, int, str]] = deque(maxlen=cfg.rejected_closures_kept)
        self._last_stamp: int | None = None
        self._last_pose: np.ndarray | None = None
        self._last_cov_block: np.ndarray | None = None
        self._rel = np.zeros(self.pose_size)
        self._kf_ref: tuple[float, ...] = ()
        self._version = 0
        self._optimized_version = 0
        self._applied_version = 0
        self._estimate_version = 0
        self._closure_version = 0
        # odometry edge into each keyframe (-1: none)
        self._kf_edge = GrowableArray((), np.int64, 64)
        self._marginal_cache: tuple[tuple[int, int], int, np.ndarray] | None = None
        self._restart_pending = False
        self._warned: set[str] = set()
        self._future_ns = (
            None if math.isinf(cfg.closure_future_seconds)
            else int(round(cfg.closure_future_seconds * 1e9))
        )
        self._closure_stamps: dict[int, tuple[int, int]] = {}  # closure edge -> (t_i, t_j)
        self._closure_keys: set[tuple[int, int]] = set()  # stamp pairs in the graph or queue
        self._unverified: set[int] = set()  # closure edges not yet through the gate
        self._removal_version = 0  # snapshots older than the last edge removal are stale

    def reset(self) -> None:
        """Forget the graph, odometry and queues; keep the configuration and counters."""
        self._counters["closures_dropped_on_reset"] += len(self._queue)
        self._generation += 1
        self._init_state()

    # ----------------------------------------------------------------- counters
    @property
    def counters(self) -> dict[str, int]:
        """Named counters (a copy); rejections appear as ``*_rejected_<reason>``."""
        return dict(self._counters)

    def _count(self, name: str, amount: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + amount

    def _warn_once(self, key: str, message: str, *args: Any) -> None:
        if key not in self._warned:
            self._warned.add(key)
            LOG.warning(message, *args)

    # ----------------------------------------------------------------- odometry
    def _reject_odometry(
        self, reason: str, message: str, detail: str | None = None
    ) -> OdometryOutcome:
        self._count(f"odometry_rejected_{reason}")
        LOG.warning("odometry rejected (%s): %s", reason, message)
        return OdometryOutcome(False, reason, detail=detail)

    def count_rejected_odometry(
        self, reason: str, message: str = "", detail: str | None = None
    ) -> OdometryOutcome:
        """Record an odometry message rejected before it reached :meth:`add_odometry`.

        For callers that parse messages first (the node, bag replay: e.g. a message that
        ``msg_adapters`` refuses, ``reason='invalid_pose'``, ``detail=exc.reason``), so that
        :attr:`counters` account for every message received: counts ``odometry_received``
        and ``odometry_rejected_<reason>`` and logs the warning.  Nothing else changes.
        """
        self._counters["odometry_received"] += 1
        return self._reject_odometry(reason, message or reason, detail)

    def add_odometry(
        self,
        stamp_ns: int,
        pose7: Any,
        cov6: Any = None,
        frame_id: str | None = None,
        child_frame_id: str | None = None,
    ) -> OdometryOutcome:
        """Take one odometry message.

        Parameters
        ----------
        stamp_ns
            Message stamp (int nanoseconds); must be newer than the previous accepted one.
        pose7
            Pose of ``base_frame`` in ``odom_frame``: ``(x, y, z, qx, qy, qz, qw)``.
        cov6
            ROS 6x6 (or flat 36) covariance; meaning set by ``odometry_covariance``.
            ``None`` = unknown (as all-zero).  Ignored in ``fixed`` mode.
        frame_id, child_frame_id
            If given, checked against ``odom_frame`` / ``base_frame`` (``'bad_frame'``).

        Returns
        -------
        OdometryOutcome
        """
        self._counters["odometry_received"] += 1
        stamp = int(stamp_ns)
        cfg = self.config
        if frame_id is not None and frame_id != cfg.odom_frame:
            return self._reject_odometry(
                "bad_frame", f"frame_id {frame_id!r} is not odom_frame {cfg.odom_frame!r}"
            )
        if child_frame_id is not None and child_frame_id != cfg.base_frame:
            return self._reject_odometry(
                "bad_frame",
                f"child_frame_id {child_frame_id!r} is not base_frame {cfg.base_frame!r}",
            )
        if stamp <= 0:
            return self._reject_odometry(stamp_reason(stamp), f"stamp {stamp} ns is not set")
        last = self._last_stamp
        if last is not None and stamp <= last:
            reason = "duplicate_stamp" if stamp == last else "out_of_order"
            return self._reject_odometry(reason, f"stamp {stamp} ns is not after {last} ns")
        raw, detail, problem = check_pose7(pose7, cfg.max_translation)
        if raw is None:
            return self._reject_odometry("invalid_pose", f"pose ({detail}): {problem}", detail)
        pose = self._internal_pose(raw)
        block = None
        if cfg.odometry_covariance != "fixed":
            block, outcome = self._odometry_covariance(cov6)
            if outcome is not None:
                return outcome
        self._counters["odometry_accepted"] += 1
        keyframe = None
        if self._kf_stamps.size == 0:
            keyframe = self._first_keyframe(stamp, pose, block)
        elif self._restart_pending:
            self._restart_odometry(stamp, pose, block)
        else:
            keyframe = self._advance(stamp, pose, block)
        self._history.append(stamp, pose)
        self._last_stamp, self._last_pose, self._last_cov_block = stamp, pose, block
        added = self._drain_queue(stamp) if self._queue else 0
        return OdometryOutcome(True, None, keyframe, added)

    def _internal_pose(self, raw: list[float]) -> np.ndarray:
        """Normalized internal pose of a validated ROS pose (plain floats)."""
        x, y, z, qx, qy, qz, qw = raw
        if self.dim == 3:
            n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            return np.array([x, y, z, qx / n, qy / n, qz / n, qw / n])
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return np.array([x, y, yaw - 2.0 * math.pi if yaw >= math.pi else yaw])

    def _odometry_covariance(self, cov6: Any) -> tuple[np.ndarray | None, OdometryOutcome | None]:
        """Validated covariance block of a message (None = unknown) or a rejection."""
        block = None if cov6 is None else covariance_block(cov6, self.dim)
        if cov6 is not None and block is None:
            return None, self._reject_odometry("bad_shape", "covariance: expected 36 values")
        if block is None:
            problem = "all_zero"
        elif self.dim == 2:  # the per-message path, in plain floats
            m = block.tolist()
            problem = covariance_problem_3x3(m)
            if problem is None and max(m[0][0], m[1][1], m[2][2]) > self._limits.max_variance:
                block = clamp_large_variances(block, self._limits.max_variance)
        else:
            problem = covariance_problem(block)
            if problem is None and float(block.diagonal().max()) > self._limits.max_variance:
                block = clamp_large_variances(block, self._limits.max_variance)
        if problem is None:
            return block, None
        if problem != "all_zero":
            return None, self._reject_odometry(problem, f"covariance is {problem}")
        if self.config.unknown_covariance_odometry == "reject":
            return None, self._reject_odometry(
                "all_zero",
                "covariance is all zero (unknown) and unknown_covariance_odometry is 'reject'",
            )
        self._warn_once(
            "odometry_all_zero",
            "odometry covariance is all zero (unknown): using odometry_stddev for the edges "
            "concerned (warned once)",
        )
        return None, None

    def _first_keyframe(self, stamp: int, pose: np.ndarray, block: np.ndarray | None) -> int:
        index = self._store.add_pose(pose, fixed=True)
        self._kf_edge.append_one(-1)
        self._kf_stamps.append_one(stamp)
        self._kf_odom.append_one(pose)
        self._start_interval(pose, block)
        self._count("keyframes")
        self._version += 1
        return index

    def _start_interval(self, pose: np.ndarray, block: np.ndarray | None) -> None:
        """Reset the interval bookkeeping at a new keyframe with odometry pose ``pose``."""
        start_cov = None
        if self.config.odometry_covariance == "absolute" and block is not None:
            start_cov = parent_to_body_covariance(block, pose, self.dim)
        self._interval.reset(start_cov)
        self._rel = se2.identity() if self.dim == 2 else se3.identity()
        self._kf_ref = self._reference(pose)

    def _reference(self, pose: np.ndarray) -> tuple[float, ...]:
        """Plain-float form of a keyframe's odometry pose for :meth:`_relative_to_keyframe`."""
        p = pose.tolist()
        if self.dim == 2:
            return (math.cos(p[2]), math.sin(p[2]), p[0], p[1], p[2])
        return (p[0], p[1], p[2], -p[3], -p[4], -p[5], p[6])

    def _relative_to_keyframe(self, pose: np.ndarray) -> np.ndarray:
        """``between(O_last_keyframe, pose)`` in plain floats (the per-message path)."""
        p = pose.tolist()
        r = self._kf_ref
        if self.dim == 2:
            c, s, x0, y0, th0 = r
            dx, dy = p[0] - x0, p[1] - y0
            dth = (p[2] - th0 + math.pi) % (2.0 * math.pi) - math.pi
            return np.array([c * dx + s * dy, -s * dx + c * dy, dth])
        x0, y0, z0, ax, ay, az, aw = r  # (ax, ay, az, aw) = conjugate of the keyframe's q
        vx, vy, vz = p[0] - x0, p[1] - y0, p[2] - z0
        # rotate v by the conjugate quaternion: v + 2w (u x v) + 2 u x (u x v)
        cx, cy, cz = ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx
        tx = vx + 2.0 * (aw * cx + ay * cz - az * cy)
        ty = vy + 2.0 * (aw * cy + az * cx - ax * cz)
        tz = vz + 2.0 * (aw * cz + ax * cy - ay * cx)
        bx, by, bz, bw = p[3], p[4], p[5], p[6]
        return np.array([
            tx, ty, tz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ])

    def _advance(self, stamp: int, pose: np.ndarray, block: np.ndarray | None) -> int | None:
        """Account for a message after the first; make a keyframe if the policy says so."""
        rel = self._relative_to_keyframe(pose)
        mode = self.config.odometry_covariance
        if mode == "delta":
            self._interval.add_delta(rel, block)
        elif mode == "absolute":
            self._interval.set_absolute(block, pose)
        else:
            self._interval.messages += 1
        self._rel = rel
        distance, angle = motion_magnitude(rel, self.dim)
        elapsed = stamp - int(self._kf_stamps.view()[-1])
        if not self._policy.is_keyframe(distance, angle, elapsed):
            return None
        return self._add_keyframe(stamp, pose, block, rel)

    def _edge_information(self, cov: np.ndarray, field: str) -> np.ndarray:
        """Information (g2o parameterization) of a body-frame ROS-ordered covariance."""
        cov6 = embed_2d(cov) if self.dim == 2 else cov
        return covariance_to_information(cov6, self.config.mode, self._limits, field)

    def _add_keyframe(
        self, stamp: int, pose: np.ndarray, block: np.ndarray | None, rel: np.ndarray
    ) -> int:
        cov, defaulted = self._interval.covariance(rel)
        if defaulted:
            self._count("odometry_default_covariance")
        try:
            info = self._edge_information(cov, "odometry interval covariance")
        except InvalidCovarianceError as exc:
            self._count("odometry_default_covariance")
            LOG.warning("odometry edge covariance unusable (%s): using odometry_stddev", exc)
            info = self._edge_information(self._default_odometry_cov, "odometry_stddev")
        index = self._kf_stamps.size
        self._pending_measurements.append(rel)
        self._pending_information.append(info)
        self._kf_stamps.append_one(stamp)
        self._kf_odom.append_one(pose)
        self._start_interval(pose, block)
        self._count("keyframes")
        self._version += 1
        return index

    @property
    def _graph(self) -> PoseGraph:
        """The pose graph with every keyframe in it (pending keyframes flushed first)."""
        if self._pending_measurements:
            self._flush_keyframes()
        return self._store

    def _flush_keyframes(self) -> None:
        """Append the pending keyframes and their odometry edges in one vectorised batch.

        Keyframe ``m`` starts at ``X_base * between(O_base, O_m)``, ``base`` being the last
        keyframe already in the graph: the latest estimate composed with the odometry since
        (the same as composing the odometry edges one by one, without the per-call cost).
        """
        store = self._store
        base = store.num_poses - 1
        count = len(self._pending_measurements)
        odom = self._kf_odom.view()[base: base + count + 1]
        poses = self._compose(store.poses[base], self._between(odom[0], odom[1:]))
        indices = store.add_poses(poses)
        edges = store.add_edges(
            np.concatenate([[base], indices[:-1]]),
            indices,
            np.asarray(self._pending_measurements),
            np.asarray(self._pending_information),
            EdgeKind.ODOMETRY,
        )
        self._kf_edge.append(edges)
        self._pending_measurements.clear()
        self._pending_information.clear()

    def _restart_odometry(self, stamp: int, pose: np.ndarray, block: np.ndarray | None) -> None:
        """First message after a 'restart' resume: it is taken to be at the last keyframe."""
        self._restart_pending = False
        self._kf_odom.view()[-1] = pose
        self._start_interval(pose, block)
        LOG.info("odometry restarted after resume: re-anchored keyframe %d", self.num_keyframes - 1)

    def _compose(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return se2.compose(a, b) if self.dim == 2 else se3.compose(a, b)

    def _between(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return se2.between(a, b) if self.dim == 2 else se3.between(a, b)

    def _inverse(self, a: np.ndarray) -> np.ndarray:
        return se2.inverse(a) if self.dim == 2 else se3.inverse(a)

    # ----------------------------------------------------------------- loop closures
    @property
    def pending_closures(self) -> int:
        """Closures waiting for odometry to cover their newer stamp."""
        return len(self._queue)

    def _reject_closure(
        self,
        reason: str,
        message: str,
        stamp_i: int | None = None,
        stamp_j: int | None = None,
        detail: str | None = None,
    ) -> ClosureOutcome:
        self._count(f"closures_rejected_{reason}")
        LOG.warning("loop closure rejected (%s): %s", reason, message)
        pair = None
        if stamp_i is not None and stamp_j is not None and self._kf_stamps.size:
            k, l_ = self._nearest_keyframe(stamp_i), self._nearest_keyframe(stamp_j)
            if k != l_:
                pair = (k, l_)
                self._rejected.append((k, l_, reason))
        return ClosureOutcome("rejected", reason, None, pair, detail)

    def count_rejected_closure(
        self, reason: str, message: str = "", detail: str | None = None
    ) -> ClosureOutcome:
        """Record a loop closure rejected before it reached :meth:`add_loop_closure`.

        As :meth:`count_rejected_odometry` (e.g. ``reason='bad_frame_id_stamp'`` when the
        ``header.frame_id`` stamp does not parse): counts ``closures_received`` and
        ``closures_rejected_<reason>``; nothing else changes.
        """
        self._counters["closures_received"] += 1
        return self._reject_closure(reason, message or reason, detail=detail)

    def add_loop_closure(
        self,
        stamp_i_ns: int,
        stamp_j_ns: int,
        rel_pose7: Any,
        cov6: Any,
        frame_id: str | None = None,
    ) -> ClosureOutcome:
        """Take a loop closure between two stamps.

        Parameters
        ----------
        stamp_i_ns, stamp_j_ns
            Older and newer stamp (int nanoseconds), ``stamp_i_ns < stamp_j_ns``.
        rel_pose7
            Pose of the robot at ``t_j`` in the robot frame at ``t_i``,
            ``(x, y, z, qx, qy, qz, qw)``.
        cov6
            ROS 6x6 (or flat 36) covariance, along the axes of the robot frame at ``t_i``.
        frame_id
            If given, checked against ``base_frame`` (``'bad_frame'``).

        Returns
        -------
        ClosureOutcome
        """
        self._counters["closures_received"] += 1
        ti, tj = int(stamp_i_ns), int(stamp_j_ns)
        if frame_id is not None and frame_id != self.config.base_frame:
            return self._reject_closure(
                "bad_frame", f"frame_id {frame_id!r} is not base_frame {self.config.base_frame!r}"
            )
        if ti <= 0 or tj <= 0:
            return self._reject_closure(
                stamp_reason(min(ti, tj)), f"stamps ({ti}, {tj} ns) are not set"
            )
        if ti >= tj:
            return self._reject_closure(
                "stamp_order", f"stamp_i {ti} ns must be older than stamp_j {tj} ns"
            )
        if (ti, tj) in self._closure_keys:
            return self._reject_closure(
                "duplicate", f"a closure between {ti} and {tj} ns was already received", ti, tj
            )
        raw, detail, problem = check_pose7(rel_pose7, self.config.max_translation)
        if raw is None:
            return self._reject_closure(
                "invalid_pose", f"relative pose ({detail}): {problem}", ti, tj, detail
            )
        z = self._internal_pose(raw)
        cov_input = np.zeros(36) if cov6 is None else cov6
        try:
            covariance_to_information(
                cov_input, self.config.mode, self._limits, "loop closure covariance"
            )
            defaulted, block = False, covariance_block(cov_input, self.dim)
        except InvalidCovarianceError as exc:
            if exc.reason != "all_zero" or self.config.unknown_covariance_loop == "reject":
                return self._reject_closure(exc.reason, str(exc), ti, tj)
            self._warn_once(
                "loop_all_zero",
                "loop closure covariance is all zero (unknown): using loop_default_stddev "
                "(warned once)",
            )
            defaulted, block = True, None
        if block is None:
            cov_body = self._default_loop_cov.copy()
        else:
            block = clamp_large_variances(block, self._limits.max_variance)
            cov_body = parent_to_body_covariance(block, z, self.dim)
        pending = _PendingClosure(ti, tj, z, cov_body, defaulted)
        early = self._early_stamp_problem(ti)
        if early is not None:
            return self._reject_closure(early[0], early[1], ti, tj)
        if self._last_stamp is None or tj > self._last_stamp:
            if self._is_too_far_ahead(tj, self._last_stamp):
                return self._reject_closure(
                    "future_stamp",
                    f"stamp_j {tj} ns is more than closure_future_seconds "
                    f"({self.config.closure_future_seconds} s) ahead of the latest odometry "
                    f"({self._last_stamp} ns)",
                    ti, tj,
                )
            if len(self._queue) >= self.config.closure_queue_size:
                return self._reject_closure(
                    "queue_full",
                    f"stamp_j {tj} ns is ahead of the odometry and the queue holds "
                    f"{len(self._queue)} closures",
                    ti, tj,
                )
            self._queue.append(pending)
            self._closure_keys.add((ti, tj))
            self._count("closures_queued")
            return ClosureOutcome("queued")
        return self._insert_closure(pending)

    def _is_too_far_ahead(self, stamp_j: int, odometry_stamp: int | None) -> bool:
        """Whether ``stamp_j`` is beyond ``closure_future_seconds`` past the odometry."""
        if self._future_ns is None or odometry_stamp is None:
            return False
        return stamp_j - odometry_stamp > self._future_ns

    def _early_stamp_problem(self, ti: int) -> tuple[str, str] | None:
        """Reject the older stamp before queueing if it can already never be resolved."""
        if not self._kf_stamps.size:
            return None
        first = int(self._kf_stamps.view()[0])
        if ti < first:
            return "unknown_stamp", f"stamp_i {ti} ns is before the first odometry ({first} ns)"
        if self._is_keyframe_stamp(ti):
            return None
        oldest = self._history.oldest_stamp
        if oldest is not None and ti < oldest:
            return "too_old", f"stamp_i {ti} ns is older than the kept odometry ({oldest} ns)"
        return None

    def _is_keyframe_stamp(self, stamp: int) -> bool:
        stamps = self._kf_stamps.view()
        k = int(np.searchsorted(stamps, stamp))
        return k < stamps.shape[0] and int(stamps[k]) == stamp

    def _nearest_keyframe(self, stamp: int) -> int:
        """Index of the keyframe whose stamp is nearest (ties: the older one)."""
        stamps = self._kf_stamps.view()
        k = int(np.searchsorted(stamps, stamp))
        if k == 0:
            return 0
        if k == stamps.shape[0]:
            return k - 1
        return k - 1 if stamp - stamps[k - 1] <= stamps[k] - stamp else k

    def _odometry_at(self, stamp: int, keyframe: int) -> np.ndarray:
        """Odometry pose at ``stamp`` (exact at keyframe stamps, else from the history)."""
        if int(self._kf_stamps.view()[keyframe]) == stamp:
            return self._kf_odom.view()[keyframe].copy()
        return self._history.lookup(stamp)

    def _insert_closure(self, c: _PendingClosure) -> ClosureOutcome:
        """Re-anchor a validated closure between keyframes and add it to the graph."""
        if not self._kf_stamps.size:
            return self._reject_closure("unknown_stamp", "no odometry received yet")
        first = int(self._kf_stamps.view()[0])
        if c.stamp_i < first:
            return self._reject_closure(
                "unknown_stamp", f"stamp_i {c.stamp_i} ns is before the first odometry"
            )
        k, l_ = self._nearest_keyframe(c.stamp_i), self._nearest_keyframe(c.stamp_j)
        if k == l_:
            return self._reject_closure(
                "self_loop",
                f"both stamps ({c.stamp_i}, {c.stamp_j} ns) are nearest to keyframe {k}",
            )
        try:
            o_i = self._odometry_at(c.stamp_i, k)
            o_j = self._odometry_at(c.stamp_j, l_)
        except StampOutOfRange as exc:  # 'empty' = history lost at a resume: too old as well
            reason = "too_old" if exc.reason == "empty" else exc.reason
            return self._reject_closure(reason, str(exc), c.stamp_i, c.stamp_j)
        kf_odom = self._kf_odom.view()
        a = self._between(kf_odom[k], o_i)
        b_inv = self._between(kf_odom[l_], o_j)
        z_kl = self._compose(self._compose(a, c.measurement), self._inverse(b_inv))
        cov_kl = propagate_covariance(c.cov_body, group(self.dim).adjoint(b_inv))
        try:
            info = self._edge_information(cov_kl, "loop closure covariance")
        except InvalidCovarianceError as exc:
            return self._reject_closure(exc.reason, str(exc), c.stamp_i, c.stamp_j)
        edge = self._graph.add_edge(k, l_, z_kl, info, EdgeKind.LOOP_CLOSURE)
        self._closure_stamps[edge] = (c.stamp_i, c.stamp_j)
        self._closure_keys.add((c.stamp_i, c.stamp_j))
        self._unverified.add(edge)
        self._closure_version += 1
        self._count("closures_accepted")
        if c.defaulted:
            self._count("closures_default_covariance")
        self._version += 1
        return ClosureOutcome("accepted", None, edge, (k, l_))

    def _drain_queue(self, stamp: int) -> int:
        """Insert the waiting closures whose newer stamp the odometry now covers."""
        added = 0
        keep: deque[_PendingClosure] = deque()
        while self._queue:
            c = self._queue.popleft()
            if c.stamp_j > stamp:
                if not self._is_too_far_ahead(c.stamp_j, stamp):
                    keep.append(c)
                    continue
                # queued before any odometry arrived, too far ahead of it
                self._closure_keys.discard((c.stamp_i, c.stamp_j))
                self._reject_closure(
                    "future_stamp",
                    f"stamp_j {c.stamp_j} ns is more than closure_future_seconds "
                    f"({self.config.closure_future_seconds} s) ahead of the odometry "
                    f"({stamp} ns)",
                    c.stamp_i, c.stamp_j,
                )
                continue
            self._closure_keys.discard((c.stamp_i, c.stamp_j))
            added += self._insert_closure(c).accepted
        self._queue = keep
        return added

    # ----------------------------------------------------------------- optimization
    @property
    def needs_optimization(self) -> bool:
        """Whether the graph changed since the last optimization was applied."""
        has_edges = self._store.num_edges > 0 or bool(self._pending_measurements)
        return self._version != self._optimized_version and has_edges

    def solver_config(self) -> SolverConfig:
        """Solver settings from the configuration: warm start, ``max_iterations``, kernels."""
        cfg = self.config
        return SolverConfig(
            algorithm=cfg.solver_algorithm,
            max_iterations=cfg.max_iterations,
            initialization="none",
            kernels=RobustKernels(
                odometry=RobustKernel(cfg.odometry_kernel, cfg.odometry_kernel_width),
                loop_closure=RobustKernel(cfg.loop_closure_kernel, cfg.loop_closure_kernel_width),
            ),
        )

    def prepare_optimization(self) -> OptimizationSnapshot:
        """Copy what the solver needs (call under the caller's lock; O(graph size) copy)."""
        graph = self._graph
        return OptimizationSnapshot(
            graph=graph.copy(),
            solver_config=self.solver_config(),
            num_keyframes=graph.num_poses,
            version=self._version,
            generation=self._generation,
            new_closures=np.array(sorted(self._unverified), dtype=np.int64),
            max_error=self.config.loop_closure_max_error,
            verify=self.config.loop_closure_verify,
        )

    def _result_fault(
        self, snapshot: OptimizationSnapshot, result: OptimizationResult
    ) -> tuple[str, str] | None:
        """Why a result must not replace the estimate, as ``(status, message)``, or None."""
        n = snapshot.num_keyframes
        if result.status not in _ACCEPTED_STATUSES:
            return result.status, result.message or "solver failed"
        poses = np.asarray(result.poses, dtype=float)
        if poses.shape != (n, self.pose_size):
            return "invalid", f"poses have shape {poses.shape}, expected {(n, self.pose_size)}"
        if not np.isfinite(poses).all():
            return "invalid", f"{int((~np.isfinite(poses)).any(axis=1).sum())} non-finite poses"
        if self.dim == 3 and n:
            error = float(np.abs(np.linalg.norm(poses[:, 3:], axis=1) - 1.0).max())
            if error > _MAX_QUAT_NORM_ERROR:
                return "invalid", f"quaternion norms off 1 by up to {error:.3g}"
        chi2_initial, chi2_final = float(result.chi2_initial), float(result.chi2_final)
        if not math.isfinite(chi2_final):
            return "invalid", f"chi2 is {chi2_final}"
        if chi2_final < 0.0:
            return "invalid", (
                f"chi2 is negative ({chi2_final:.6g}): an information matrix is indefinite"
            )
        limit = chi2_initial + _DIVERGENCE_RTOL * abs(chi2_initial) + 1e-9
        if math.isfinite(chi2_initial) and chi2_final > limit:
            return "diverged", f"chi2 rose from {chi2_initial:.6g} to {chi2_final:.6g}"
        return None

    def apply_optimization(
        self, snapshot: OptimizationSnapshot, result: OptimizationResult
    ) -> OptimizationSummary:
        """Accept an optimization result computed on ``snapshot``.

        Faults never replace the last good estimate: a result whose status is not
        ``converged``, ``max_iterations`` or ``stopped`` (``'failed'``: singular or
        indefinite system, non-finite step, solver exception), with poses of the wrong
        shape, non-finite or (3D) non-unit (``'invalid'``), a non-finite chi2
        (``'invalid'``), or a chi2 above the initial one (``'diverged'``) is refused,
        counted (``optimizations_failed`` and ``optimization_fault_<status>``) and logged;
        ``summary.status`` / ``summary.message`` say why.  Either way
        :attr:`needs_optimization` stays false until the graph changes again (no busy retry
        of a failing problem).

        Consistency gate: the loop closures :func:`run_optimization` rejected
        (``result.rejected_edges``; the result is already the optimization without them)
        are removed from the graph, counted as ``closures_rejected_inconsistent`` and
        logged with their two stamps.  The remaining new closures are checked again at the
        result's poses; if one fails (a result that did not come from
        :func:`run_optimization`), the failing closures are removed, the pre-run estimate
        is kept (``status='inconsistent'``) and the graph is marked changed, so the next
        optimization runs without them.

        Otherwise the snapshot's keyframes take the new poses and keyframes added after the
        snapshot are re-based: ``X_m = X_new[n-1] * between(O_{n-1}, O_m)``.  A result from
        before a :meth:`reset`, older than one already applied, or from before closures
        were removed, is discarded (``status='stale'``).
        """
        n = snapshot.num_keyframes
        summary = OptimizationSummary(
            accepted=False,
            status=result.status,
            keyframes=n,
            edges=snapshot.graph.num_edges,
            iterations=int(result.iterations),
            chi2_initial=float(result.chi2_initial),
            chi2_final=float(result.chi2_final),
            time_ms=1e3 * float(result.time_s),
            message=result.message,
        )
        if (
            snapshot.generation != self._generation
            or snapshot.version < self._applied_version
            or snapshot.version < self._removal_version
        ):
            summary.status = "stale"
            LOG.info("optimization result discarded: the back-end changed meanwhile")
            return summary
        self._applied_version = snapshot.version
        self._optimized_version = snapshot.version
        fault = self._result_fault(snapshot, result)
        if fault is not None:
            summary.status, summary.message = fault
            self._count("optimizations_failed")
            self._count(f"optimization_fault_{summary.status}")
            LOG.warning(
                "optimization not applied (%s: %s); keeping the last good estimate",
                summary.status, summary.message,
            )
            return summary
        poses = np.asarray(result.poses, dtype=float)
        rejected = np.asarray(getattr(result, "rejected_edges", ()), dtype=np.int64).reshape(-1)
        distances = np.asarray(getattr(result, "rejected_distances", ()), dtype=float).reshape(-1)
        if distances.shape != rejected.shape:
            distances = np.full(rejected.shape, np.nan)
        # only new closures can be gated out (whatever else a result claims)
        mine = np.isin(rejected, snapshot.new_closures)
        rejected, distances = rejected[mine], distances[mine]
        candidates = np.setdiff1d(snapshot.new_closures, rejected)
        late = np.zeros(0, dtype=np.int64)
        if 0.0 < snapshot.max_error < math.inf and candidates.size:
            d = edge_distances(snapshot.graph, poses, candidates)
            late = candidates[d > snapshot.max_error]
            if late.size:
                rejected = np.concatenate([rejected, late])
                distances = np.concatenate([distances, d[d > snapshot.max_error]])
        if not late.size:  # every new closure went through the gate
            self._unverified.difference_update(snapshot.new_closures.tolist())
        if rejected.size:
            self._gate_out(rejected, distances, snapshot, accounted=not late.size)
            summary.closures_rejected = int(rejected.size)
        if late.size:
            summary.status = "inconsistent"
            summary.message = (
                f"{late.size} new loop closures contradict the result; removed them and kept "
                "the previous estimate"
            )
            LOG.warning("optimization not applied: %s", summary.message)
            return summary
        summary.edges = snapshot.graph.num_edges - int(rejected.size)
        summary.rebased = self._apply_poses(poses)
        summary.accepted = True
        self._count("optimizations")
        LOG.info(
            "optimized %d keyframes, %d edges: %d iterations, chi2 %.6g -> %.6g, %.1f ms (%s)%s%s",
            n, summary.edges, summary.iterations, summary.chi2_initial, summary.chi2_final,
            summary.time_ms, summary.status,
            f", {summary.rebased} newer keyframes re-based" if summary.rebased else "",
            f", {rejected.size} inconsistent loop closures removed" if rejected.size else "",
        )
        return summary

    def _gate_out(
        self,
        edges: np.ndarray,
        distances: np.ndarray,
        snapshot: OptimizationSnapshot,
        accounted: bool,
    ) -> None:
        """Remove closures the consistency gate rejected; count and log each.

        ``accounted``: the result being applied was computed without them, so their
        removal needs no new optimization.
        """
        order = np.argsort(edges)
        edges, distances = edges[order], distances[order]
        graph = self._graph
        for edge, d in zip(edges.tolist(), distances.tolist(), strict=True):
            ti, tj = self._closure_stamps.get(edge, (-1, -1))
            k, l_ = int(graph.edge_i[edge]), int(graph.edge_j[edge])
            self._rejected.append((k, l_, "inconsistent"))
            self._count("closures_rejected_inconsistent")
            self._counters["closures_accepted"] -= 1
            LOG.warning(
                "loop closure rejected (inconsistent): %d ns -> %d ns (keyframes %d -> %d) "
                "is %.3g standard deviations off after optimization "
                "(loop_closure_max_error %.3g)",
                ti, tj, k, l_, d, snapshot.max_error,
            )
        unchanged = self._version == snapshot.version
        self._remove_edges(edges)
        if accounted and unchanged:
            self._optimized_version = self._version

    def _remove_edges(self, edges: np.ndarray) -> None:
        """Remove loop closure edges and renumber the bookkeeping that refers to edges."""
        edges = np.unique(np.asarray(edges, dtype=np.int64))
        self._graph.remove_edges(edges)

        def renumber(old: int) -> int:
            return old - int(np.searchsorted(edges, old))

        gone = set(edges.tolist())
        kf_edge = self._kf_edge.view()
        valid = kf_edge >= 0
        kf_edge[valid] -= np.searchsorted(edges, kf_edge[valid])
        self._closure_stamps = {
            renumber(e): v for e, v in self._closure_stamps.items() if e not in gone
        }
        self._unverified = {renumber(e) for e in self._unverified if e not in gone}
        self._closure_version += 1
        self._version += 1
        self._removal_version = self._version

    def _apply_poses(self, poses: np.ndarray) -> int:
        """Set the first ``len(poses)`` keyframes, re-base the rest; return how many re-based."""
        n = poses.shape[0]
        new = self._graph.poses.copy()
        new[:n] = poses
        extra = self._graph.num_poses - n
        if extra > 0 and n > 0:
            odom = self._kf_odom.view()
            new[n:] = self._compose(poses[n - 1], self._between(odom[n - 1], odom[n:]))
        self._graph.set_poses(new)
        self._estimate_version += 1
        return max(extra, 0) if n > 0 else 0

    def optimize_now(self) -> OptimizationSummary:
        """:meth:`prepare_optimization`, :func:`run_optimization`, :meth:`apply_optimization`."""
        snapshot = self.prepare_optimization()
        return self.apply_optimization(snapshot, run_optimization(snapshot))

    # ----------------------------------------------------------------- outputs
    @property
    def graph(self) -> PoseGraph:
        """The pose graph (keyframe ``k`` is pose/vertex ``k``); treat as read-only."""
        return self._graph

    @property
    def num_keyframes(self) -> int:
        """Number of keyframes."""
        return self._kf_stamps.size

    @property
    def last_odometry_stamp(self) -> int | None:
        """Stamp of the latest accepted odometry message (ns)."""
        return self._last_stamp

    def keyframe_stamps(self) -> np.ndarray:
        """Keyframe stamps, ``(N,)`` int64 nanoseconds (a copy)."""
        return self._kf_stamps.view().copy()

    def keyframe_poses(self) -> np.ndarray:
        """Optimized keyframe poses in the map frame, ``(N, 3|7)`` (a copy)."""
        return self._graph.poses.copy()

    def keyframe_odometry_poses(self) -> np.ndarray:
        """Odometry poses of the keyframes (odom frame), ``(N, 3|7)`` (a copy)."""
        return self._kf_odom.view().copy()

    def map_to_odom(self) -> np.ndarray:
        """``T_map_odom = X_last_keyframe * inv(O_last_keyframe)`` as ``(x, y, z, qx, qy, qz, qw)``.

        Identity before the first odometry message.
        """
        if not self._kf_stamps.size:
            return pose_to_pose7(np.zeros(3), 2)
        x = self._graph.poses[-1]
        o = self._kf_odom.view()[-1]
        return pose_to_pose7(self._compose(x, self._inverse(o)), self.dim)

    def _marginal_body(self, index: int) -> np.ndarray:
        """Marginal covariance of keyframe ``index`` from the graph, body frame, ROS order."""
        from graph_slam_backend.solver.marginals import marginal_covariances

        try:
            cov = np.asarray(marginal_covariances(self._graph, [index])[0], dtype=float)
        except Exception as exc:  # numerical trouble must not stop the pose output
            LOG.warning("marginal covariance of keyframe %d failed: %s", index, exc)
            return np.zeros((self.tangent_size, self.tangent_size))
        if self.dim == 2:  # 2D increments are component-wise: the marginal is along map axes
            return parent_to_body_covariance(cov, self._graph.poses[index], 2)
        return g2o_to_ros_covariance(cov)  # 3D: right increments, g2o parameterization

    def _edge_covariance_ros(self, edge: int) -> np.ndarray:
        """Covariance of an edge (inverse information) in ROS parameterization."""
        cov = np.linalg.inv(self._graph.information[edge])
        return cov if self.dim == 2 else g2o_to_ros_covariance(cov)

    def _last_keyframe_covariance(self) -> np.ndarray:
        """Marginal covariance of the last keyframe (body frame, ROS order), cached.

        The marginal is computed from the graph once per estimate and set of loop closures.
        Keyframes added since are leaves hanging off that keyframe by odometry edges with
        zero error, so their marginal is the first-order propagation along those edges,
        ``C_m = Ad(z_m^-1) C_{m-1} Ad(z_m^-1)^T + Cov(z_m)``; the cache is advanced that way
        instead of refactorizing the graph for every new keyframe.
        """
        key = (self._estimate_version, self._closure_version)
        last = self._graph.num_poses - 1
        cache = self._marginal_cache
        if cache is None or cache[0] != key or cache[1] > last:
            cache = (key, last, self._marginal_body(last))
        start, cov = cache[1], cache[2]
        for m in range(start + 1, last + 1):
            edge = int(self._kf_edge.view()[m])
            z = self._graph.measurements[edge]
            cov = propagate_covariance(cov, group(self.dim).adjoint(self._inverse(z)))
            cov = cov + self._edge_covariance_ros(edge)
        self._marginal_cache = (key, last, cov)
        return cov

    def corrected_pose(self) -> CorrectedPose | None:
        """Latest odometry pose mapped through :meth:`map_to_odom`, with its covariance.

        The covariance is the marginal covariance of the latest keyframe, carried to the
        latest message through the odometry since it
        (``Ad(D^-1) C_kf Ad(D^-1)^T + C_motion``, body frame; the motion term is omitted in
        ``fixed`` mode or when unknown), then expressed along the map axes, ROS ordered.

        Returns
        -------
        CorrectedPose or None
            ``None`` before the first odometry message.
        """
        if self._last_stamp is None or not self._kf_stamps.size:
            return None
        x_kf = self._graph.poses[-1]
        x_now = self._compose(x_kf, self._rel)
        body = self._last_keyframe_covariance()
        cov = propagate_covariance(body, group(self.dim).adjoint(self._inverse(self._rel)))
        if self.config.odometry_covariance != "fixed":
            motion, defaulted = self._interval.covariance(self._rel)
            if not defaulted:
                cov = cov + motion
        cov_map = body_to_parent_covariance(cov, x_now, self.dim)
        cov6 = embed_2d(cov_map) if self.dim == 2 else 0.5 * (cov_map + cov_map.T)
        return CorrectedPose(self._last_stamp, pose_to_pose7(x_now, self.dim), cov6)

    def graph_segments(self) -> GraphSegments:
        """Keyframe positions and edges as segments (map frame), for markers."""
        poses = self._graph.poses
        pos = np.zeros((poses.shape[0], 3))
        k = 2 if self.dim == 2 else 3
        pos[:, :k] = poses[:, :k]
        kind = self._graph.edge_kind
        segments = np.stack([pos[self._graph.edge_i], pos[self._graph.edge_j]], axis=1)
        pairs = [(a, b) for a, b, _ in self._rejected if a < len(pos) and b < len(pos)]
        rejected = np.zeros((len(pairs), 2, 3))
        if pairs:
            ij = np.asarray(pairs)
            rejected = np.stack([pos[ij[:, 0]], pos[ij[:, 1]]], axis=1)
        return GraphSegments(
            positions=pos,
            odometry=segments[kind == EdgeKind.ODOMETRY],
            loops=segments[kind == EdgeKind.LOOP_CLOSURE],
            rejected=rejected,
        )

    def rejected_closures(self) -> list[tuple[int, int, str]]:
        """Recent rejected closures as ``(keyframe_k, keyframe_l, reason)``."""
        return list(self._rejected)

    def loop_closure_stamps(self) -> dict[int, tuple[int, int]]:
        """The loop closures in the graph: ``{edge index: (stamp_i_ns, stamp_j_ns)}`` (a copy).

        The stamps are those the closure was received with (before re-anchoring onto
        keyframes).
        """
        return dict(self._closure_stamps)

    # ----------------------------------------------------------------- persistence
    @staticmethod
    def sidecar_path(path: str | os.PathLike) -> Path:
        """Where :meth:`save` puts the resume data next to the g2o file: ``<path>.json``."""
        path = Path(path)
        return path.with_name(path.name + ".json")

    def save(self, path: str | os.PathLike) -> Path:
        """Write the graph as g2o at ``path`` and the resume data at :meth:`sidecar_path`.

        Both files are written atomically (:mod:`graph_slam_backend.io.atomic_file`), the g2o file
        first; the sidecar records the g2o file's SHA-256 so :meth:`load` detects a pair that
        does not belong together. Before the g2o file is replaced, the current one is kept
        as :meth:`previous_path` (a hard link): a crash between the two renames leaves the
        new g2o file beside the old sidecar, and :meth:`load` then resumes from the previous
        complete pair.

        Returns
        -------
        pathlib.Path
            The sidecar path.
        """
        from graph_slam_backend.io.g2o import write_g2o

        path = Path(path)
        keep_previous(path, self.previous_path(path))
        write_g2o(self._graph, path)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        state = {
            "format": SIDECAR_FORMAT,
            "mode": self.config.mode,
            "g2o_sha256": digest,
            "keyframe_stamps": [int(t) for t in self._kf_stamps.view()],
            "keyframe_odometry": self._kf_odom.view().tolist(),
            "edge_kinds": self._graph.edge_kind.astype(int).tolist(),
            "fixed": np.flatnonzero(self._graph.fixed).tolist(),
            "counters": self._counters,
            "last_odometry": None if self._last_stamp is None else {
                "stamp_ns": self._last_stamp,
                "pose": self._last_pose.tolist(),
                "covariance_block": None if self._last_cov_block is None
                else self._last_cov_block.tolist(),
            },
            "relative_since_keyframe": np.asarray(self._rel).tolist(),
            "interval": self._interval.state(),
            "closure_stamps": [
                [edge, ti, tj] for edge, (ti, tj) in sorted(self._closure_stamps.items())
            ],
            "unverified_closures": sorted(self._unverified),
            "pending_closures": [
                {
                    "stamp_i": c.stamp_i, "stamp_j": c.stamp_j,
                    "measurement": c.measurement.tolist(), "cov_body": c.cov_body.tolist(),
                    "defaulted": c.defaulted,
                }
                for c in self._queue
            ],
            "config": self.config.to_dict(),
        }
        sidecar = self.sidecar_path(path)
        atomic_write_text(sidecar, json.dumps(state, indent=1, allow_nan=True) + "\n")
        return sidecar

    @staticmethod
    def previous_path(path: str | os.PathLike) -> Path:
        """Where :meth:`save` keeps the previous g2o file: ``<path>.prev``."""
        path = Path(path)
        return path.with_name(path.name + ".prev")

    @classmethod
    def load(cls, path: str | os.PathLike, config: BackendConfig | None = None) -> Backend:
        """Resume from :meth:`save` output.

        The graph (poses, edges, fixed gauge), keyframe stamps and odometry poses, counters
        and waiting closures are restored; the odometry history is not (closures older than
        the resume resolve only at exact keyframe stamps).  ``config.resume_odometry``:

        * ``continue``: the odometry continues in the saved odom frame; the next message
          (newer than the saved last one) links to the last keyframe through it, exactly
          as if the run had not stopped.
        * ``restart``: the odometry frame restarted; the first message is taken to be at the
          last keyframe (motion between the last keyframe and the restart is lost).

        Raises
        ------
        ValueError
            Missing/foreign sidecar, mode mismatch, or a g2o file that does not match it.
        """
        from graph_slam_backend.io.g2o import read_g2o

        config = config or BackendConfig()
        path = Path(path)
        sidecar = cls.sidecar_path(path)
        try:
            state = json.loads(sidecar.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read resume data {sidecar}: {exc}") from exc
        if state.get("format") != SIDECAR_FORMAT:
            raise ValueError(f"{sidecar}: not a {SIDECAR_FORMAT} file")
        if state["mode"] != config.mode:
            raise ValueError(
                f"{sidecar}: saved in mode {state['mode']!r}, config is {config.mode!r}"
            )
        if hashlib.sha256(path.read_bytes()).hexdigest() != state["g2o_sha256"]:
            previous = cls.previous_path(path)
            if not (previous.exists() and
                    hashlib.sha256(previous.read_bytes()).hexdigest() == state["g2o_sha256"]):
                raise ValueError(f"{path} does not match {sidecar} (interrupted or foreign save)")
            LOG.warning("%s: the last save was interrupted; resuming from the previous one (%s)",
                        path, previous)
            path = previous
        graph = read_g2o(path)
        stamps = np.asarray(state["keyframe_stamps"], dtype=np.int64)
        if graph.dim != config.dim or graph.num_poses != stamps.shape[0]:
            raise ValueError(f"{path}: graph does not match the resume data")
        backend = cls(config)
        backend._restore(graph, stamps, state)
        return backend

    def _restore(self, graph: PoseGraph, stamps: np.ndarray, state: dict) -> None:
        # The g2o file does not say which edges are closures or which poses are fixed: the
        # graph is rebuilt with the kinds and the gauge from the sidecar.
        kinds = np.asarray(state["edge_kinds"], dtype=np.int8)
        if kinds.shape != (graph.num_edges,):
            raise ValueError("resume data: edge kinds do not match the graph")
        fixed = np.zeros(graph.num_poses, dtype=bool)
        fixed[np.asarray(state["fixed"], dtype=np.int64)] = True
        rebuilt = PoseGraph(graph.dim)
        rebuilt.add_poses(graph.poses, fixed=fixed)
        rebuilt.add_edges(graph.edge_i, graph.edge_j, graph.measurements, graph.information,
                          kinds, check_definite=False)
        graph = rebuilt
        self._store = graph
        self._kf_stamps.replace(stamps)
        kf_edge = np.full(stamps.shape[0], -1, dtype=np.int64)
        odometry = np.flatnonzero(
            (graph.edge_kind == EdgeKind.ODOMETRY) & (graph.edge_j == graph.edge_i + 1)
        )
        kf_edge[graph.edge_j[odometry]] = odometry
        self._kf_edge.replace(kf_edge)
        self._kf_odom.replace(np.asarray(state["keyframe_odometry"], dtype=float))
        self._counters.update({k: int(v) for k, v in state["counters"].items()})
        self._closure_stamps = {
            int(e): (int(ti), int(tj)) for e, ti, tj in state.get("closure_stamps", [])
        }
        self._closure_keys = set(self._closure_stamps.values())
        self._unverified = {int(e) for e in state.get("unverified_closures", [])}
        for c in state["pending_closures"]:
            self._queue.append(_PendingClosure(
                int(c["stamp_i"]), int(c["stamp_j"]), np.asarray(c["measurement"], dtype=float),
                np.asarray(c["cov_body"], dtype=float), bool(c["defaulted"]),
            ))
            self._closure_keys.add((int(c["stamp_i"]), int(c["stamp_j"])))
        self._version = 1
        last = state["last_odometry"]
        if last is None or not stamps.size:
            return
        self._last_stamp = int(last["stamp_ns"])
        self._last_pose = np.asarray(last["pose"], dtype=float)
        block = last["covariance_block"]
        self._last_cov_block = None if block is None else np.asarray(block, dtype=float)
        self._kf_ref = self._reference(self._kf_odom.view()[-1])
        if self.config.resume_odometry == "continue":
            self._rel = np.asarray(state["relative_since_keyframe"], dtype=float)
            self._interval.restore(state["interval"])
            self._history.append(self._last_stamp, self._last_pose)
        else:
            self._restart_pending = True
            self._rel = se2.identity() if self.dim == 2 else se3.identity()


def run_optimization(
    snapshot: OptimizationSnapshot, solver_config: SolverConfig | None = None
) -> OptimizationResult:
    """Optimize a snapshot and gate its new loop closures (pure: touches nothing else).

    The snapshot's graph is optimized; if ``snapshot.max_error > 0``, the new closures
    (``snapshot.new_closures``) whose Mahalanobis distance after optimization exceeds it are
    dropped and the optimization is redone without them from the pre-run estimate (see
    :mod:`graph_slam_backend.solver.consistency`).  The snapshot's graph itself is not modified.
    A solver exception becomes a ``'failed'`` result (logged), so a caller's optimization
    thread never dies of it.

    Parameters
    ----------
    snapshot
        From :meth:`Backend.prepare_optimization`.
    solver_config
        Overrides ``snapshot.solver_config`` (warm start, ``max_iterations``, kernels from
        the back-end configuration).

    Returns
    -------
    OptimizationResult
        A :class:`~graph_slam_backend.solver.consistency.GatedOptimizationResult`
        (``rejected_edges`` etc.), or a plain failed result on an exception.
    """
    config = solver_config or snapshot.solver_config
    graph = snapshot.graph
    if graph.num_poses == 0:
        return OptimizationResult(
            poses=graph.poses.copy(), status="converged", message="empty graph",
            iterations=0, chi2_initial=0.0, chi2_final=0.0, chi2_history=[0.0],
        )
    try:
        return gated_optimize(
            graph, config, snapshot.new_closures, snapshot.max_error, snapshot.verify
        )
    except Exception as exc:  # a fault must not kill the caller's optimization thread
        LOG.exception("optimization raised %s", type(exc).__name__)
        return OptimizationResult(
            poses=graph.poses.copy(), status="failed",
            message=f"solver raised {type(exc).__name__}: {exc}",
            iterations=0, chi2_initial=math.nan, chi2_final=math.nan,
        )


Backend.run_optimization = staticmethod(run_optimization)


