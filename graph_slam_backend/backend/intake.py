"""The odometry path: checks, covariance, keyframe decisions, restart after a resume.

Data flow
---------
:meth:`OdometryIntake.add` (:meth:`Backend.add_odometry`) takes the pose of ``base_frame``
in ``odom_frame`` (as a front-end accumulates it) with its ROS 6x6 covariance.  A keyframe
(graph pose) is made when the :class:`~graph_slam_backend.backend.keyframes.KeyframePolicy`
says so; it starts at the latest optimized pose composed with the odometry since the
previous keyframe and is linked to it by an odometry edge whose measurement is
``between(O_prev, O_now)`` and whose information comes from the interval covariance (see
:mod:`graph_slam_backend.backend.keyframes` for the three ``odometry_covariance`` modes and
their formulas).  Keyframes wait in the :class:`~.keyframe_store.KeyframeStore` until the
graph is needed.  This is the per-message path (tens of microseconds): it works in plain
floats and touches numpy only where it must.

Covariance frames
-----------------
* ``odometry_covariance: delta``: the message covariance is that of the motion since the
  previous message, in the body frame (right perturbation).
* ``absolute`` odometry covariances are ROS pose covariances, i.e. along the axes of the
  message's header frame (odom frame).  They are rotated into the body frame
  (``diag(R^T, R^T) C diag(R, R)``) before use.

Rejections
----------
A rejected message changes nothing but the counters (``odometry_rejected_<reason>``) and
logs a warning naming the reason.  Reasons: ``zero_stamp``, ``negative_stamp``,
``duplicate_stamp``, ``out_of_order``, ``bad_frame``, ``invalid_pose`` (detail
``non_finite``, ``zero_quaternion`` (zero or denormal), ``non_unit_quaternion`` (norm off 1
by more than 1e-2), ``translation_too_large`` (above ``max_translation``), ``bad_shape``,
``not_numeric``), and the covariance reasons of
:func:`~graph_slam_backend.backend.measurements.checked_covariance`: ``bad_shape``,
``non_finite`` (any of the 36 entries, unused 2D axes included), ``not_symmetric``,
``negative_variance``, the (semi-)definiteness reason, and ``all_zero`` (only with
``unknown_covariance_odometry: reject``; by default the edge gets ``odometry_stddev``,
warned once).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from graph_slam_backend.backend.counters import LOG, WarnOnce
from graph_slam_backend.backend.keyframes import (
    IntervalCovariance,
    KeyframePolicy,
    motion_magnitude,
)
from graph_slam_backend.backend.measurements import (
    INTERNAL_POSE,
    checked_covariance,
    covariance_message,
    edge_information,
)
from graph_slam_backend.backend.outcomes import OdometryOutcome
from graph_slam_backend.backend.parts import BackendPart, SharedState
from graph_slam_backend.geometry import group
from graph_slam_backend.noise.information import InvalidCovarianceError
from graph_slam_backend.noise.propagation import parent_to_body_covariance, stddev_covariance
from graph_slam_backend.validation.pose import check_pose7, stamp_reason
from graph_slam_backend.validation.reasons import Reason

__all__ = ["OdometryIntake"]

Reference = tuple[float, ...]


# ------------------------------------------------------- between(O_keyframe, O) in floats
def _reference_2d(p: list[float]) -> Reference:
    return (math.cos(p[2]), math.sin(p[2]), p[0], p[1], p[2])


def _reference_3d(p: list[float]) -> Reference:
    return (p[0], p[1], p[2], -p[3], -p[4], -p[5], p[6])


def _relative_2d(p: list[float], r: Reference) -> np.ndarray:
    c, s, x0, y0, th0 = r
    dx, dy = p[0] - x0, p[1] - y0
    dth = (p[2] - th0 + math.pi) % (2.0 * math.pi) - math.pi
    return np.array([c * dx + s * dy, -s * dx + c * dy, dth])


def _relative_3d(p: list[float], r: Reference) -> np.ndarray:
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


#: Plain-float form of a keyframe's odometry pose (from ``pose.tolist()``), by dimension.
_REFERENCE = {2: _reference_2d, 3: _reference_3d}
#: ``between(O_keyframe, O)`` from that form and ``O.tolist()``, by dimension.
_RELATIVE = {2: _relative_2d, 3: _relative_3d}


class OdometryIntake(BackendPart):
    """Checks odometry messages and turns them into keyframes (see the module docstring).

    Attributes
    ----------
    last_stamp, last_pose, last_cov_block
        The latest accepted message: stamp (ns), internal odometry pose, validated
        covariance block (``None``: unknown or ``fixed`` mode).
    rel
        Odometry motion since the last keyframe, ``between(O_kf, O_last)``.
    interval
        Covariance of that motion.
    """

    def __init__(self, shared: SharedState) -> None:
        super().__init__(shared)
        config = shared.config
        self._counts = shared.counters.values  # the live dict, for the per-message increments
        self._policy = KeyframePolicy.from_config(config)
        self.default_cov = stddev_covariance(config.odometry_stddev, self.dim)
        self.interval = IntervalCovariance(
            self.dim, config.odometry_covariance, self.default_cov,
            config.relative_covariance_floor,
        )
        self._internal_pose = INTERNAL_POSE[self.dim]
        self._reference = _REFERENCE[self.dim]
        self._relative = _RELATIVE[self.dim]
        self._warn_once = WarnOnce()
        self.last_stamp: int | None = None
        self.last_pose: np.ndarray | None = None
        self.last_cov_block: np.ndarray | None = None
        self.rel = np.zeros(group(self.dim).POSE_SIZE)
        self._kf_ref: Reference = ()
        self._restart_pending = False

    # ----------------------------------------------------------------- rejections
    def reject(self, reason: str, message: str, detail: str | None = None) -> OdometryOutcome:
        """Count and log a rejected message."""
        self._counters.count(f"odometry_rejected_{reason}")
        LOG.warning("odometry rejected (%s): %s", reason, message)
        return OdometryOutcome(False, reason, detail=detail)

    def count_rejected(
        self, reason: str, message: str = "", detail: str | None = None
    ) -> OdometryOutcome:
        """Count a message rejected before :meth:`add` as received and rejected."""
        self._counts["odometry_received"] += 1
        return self.reject(reason, message or reason, detail)

    # ----------------------------------------------------------------- messages
    def add(self, stamp_ns: int, pose7: Any, cov6: Any, frame_id: str | None,
            child_frame_id: str | None) -> OdometryOutcome:
        """Take one odometry message (:meth:`Backend.add_odometry`, minus the closure queue)."""
        counts = self._counts
        counts["odometry_received"] += 1
        stamp = int(stamp_ns)
        cfg = self.config
        if frame_id is not None and frame_id != cfg.odom_frame:
            return self.reject(
                Reason.BAD_FRAME, f"frame_id {frame_id!r} is not odom_frame {cfg.odom_frame!r}"
            )
        if child_frame_id is not None and child_frame_id != cfg.base_frame:
            return self.reject(
                Reason.BAD_FRAME,
                f"child_frame_id {child_frame_id!r} is not base_frame {cfg.base_frame!r}",
            )
        if stamp <= 0:
            return self.reject(stamp_reason(stamp), f"stamp {stamp} ns is not set")
        last = self.last_stamp
        if last is not None and stamp <= last:
            reason = Reason.DUPLICATE_STAMP if stamp == last else Reason.OUT_OF_ORDER
            return self.reject(reason, f"stamp {stamp} ns is not after {last} ns")
        raw, detail, problem = check_pose7(pose7, cfg.max_translation)
        if raw is None:
            return self.reject(Reason.INVALID_POSE, f"pose ({detail}): {problem}", detail)
        pose = self._internal_pose(raw)
        block = None
        if cfg.odometry_covariance != "fixed":
            block, outcome = self._covariance(cov6)
            if outcome is not None:
                return outcome
        counts["odometry_accepted"] += 1
        keyframe = None
        newest = self._store.newest_stamp
        if newest is None:
            keyframe = self._first_keyframe(stamp, pose, block)
        elif self._restart_pending:
            self._restart(pose, block)
        else:
            keyframe = self._advance(stamp - newest, stamp, pose, block)
        self._history.append(stamp, pose)
        self.last_stamp, self.last_pose, self.last_cov_block = stamp, pose, block
        return OdometryOutcome(True, None, keyframe)

    def _covariance(self, cov6: Any) -> tuple[np.ndarray | None, OdometryOutcome | None]:
        """Validate a message's covariance: its block (None = unknown) or a rejection."""
        block, problem = checked_covariance(cov6, self.dim, self._limits.max_variance)
        if problem is None:
            return block, None
        if problem != Reason.ALL_ZERO:
            return None, self.reject(problem, covariance_message(problem))
        if self.config.unknown_covariance_odometry == "reject":
            return None, self.reject(
                Reason.ALL_ZERO,
                "covariance is all zero (unknown) and unknown_covariance_odometry is 'reject'",
            )
        self._warn_once(
            "odometry_all_zero",
            "odometry covariance is all zero (unknown): using odometry_stddev for the edges "
            "concerned (warned once)",
        )
        return None, None

    # ----------------------------------------------------------------- keyframes
    def _first_keyframe(self, stamp: int, pose: np.ndarray, block: np.ndarray | None) -> int:
        index = self._store.add_first(stamp, pose)
        self._start_interval(pose, block)
        self._counters.count("keyframes")
        return index

    def _start_interval(self, pose: np.ndarray, block: np.ndarray | None) -> None:
        """Reset the interval bookkeeping at a new keyframe with odometry pose ``pose``."""
        start_cov = None
        if self.config.odometry_covariance == "absolute" and block is not None:
            start_cov = parent_to_body_covariance(block, pose, self.dim)
        self.interval.reset(start_cov)
        self.rel = group(self.dim).identity()
        self._kf_ref = self._reference(pose.tolist())

    def _advance(
        self, elapsed: int, stamp: int, pose: np.ndarray, block: np.ndarray | None
    ) -> int | None:
        """Account for a message after the first; make a keyframe if the policy says so."""
        rel = self._relative(pose.tolist(), self._kf_ref)
        mode = self.config.odometry_covariance
        if mode == "delta":
            self.interval.add_delta(rel, block)
        elif mode == "absolute":
            self.interval.set_absolute(block, pose)
        else:
            self.interval.messages += 1
        self.rel = rel
        distance, angle = motion_magnitude(rel, self.dim)
        if not self._policy.is_keyframe(distance, angle, elapsed):
            return None
        return self._add_keyframe(stamp, pose, block, rel)

    def _add_keyframe(
        self, stamp: int, pose: np.ndarray, block: np.ndarray | None, rel: np.ndarray
    ) -> int:
        cov, defaulted = self.interval.covariance(rel)
        if defaulted:
            self._counters.count("odometry_default_covariance")
        try:
            info = edge_information(cov, self.dim, self._limits, "odometry interval covariance")
        except InvalidCovarianceError as exc:
            self._counters.count("odometry_default_covariance")
            LOG.warning("odometry edge covariance unusable (%s): using odometry_stddev", exc)
            info = edge_information(self.default_cov, self.dim, self._limits, "odometry_stddev")
        index = self._store.add(stamp, pose, rel, info)
        self._start_interval(pose, block)
        self._counters.count("keyframes")
        return index

    # ----------------------------------------------------------------- resume
    def _restart(self, pose: np.ndarray, block: np.ndarray | None) -> None:
        """First message after a 'restart' resume: it is taken to be at the last keyframe."""
        self._restart_pending = False
        self._store.move_last_odometry(pose)
        self._start_interval(pose, block)
        LOG.info("odometry restarted after resume: re-anchored keyframe %d", self._store.size - 1)

    def resume(self, last: dict[str, Any], relative: list, interval: dict) -> None:
        """Continue after the saved last message (``resume_odometry``: see :meth:`Backend.load`).

        Parameters
        ----------
        last
            The saved latest message: ``stamp_ns``, ``pose``, ``covariance_block``.
        relative, interval
            The saved motion since the last keyframe and its covariance state (used by
            ``continue``; ``restart`` drops them).
        """
        self.last_stamp = int(last["stamp_ns"])
        self.last_pose = np.asarray(last["pose"], dtype=float)
        block = last["covariance_block"]
        self.last_cov_block = None if block is None else np.asarray(block, dtype=float)
        self._kf_ref = self._reference(self._store.odometry.view()[-1].tolist())
        if self.config.resume_odometry == "continue":
            self.rel = np.asarray(relative, dtype=float)
            self.interval.restore(interval)
            self._history.append(self.last_stamp, self.last_pose)
        else:
            self._restart_pending = True
            self.rel = group(self.dim).identity()
