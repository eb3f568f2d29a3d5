"""The odometry path: checks, covariance, keyframe decisions, restart after a resume.

Data flow
---------
:meth:`OdometryIntake.add` (:meth:`Backend.add_odometry`) takes the pose of ``base_frame``
in ``odom_frame`` (as a front-end accumulates it) with its ROS 6x6 covariance.  A keyframe
(graph pose) is made when the
:class:`~graph_slam_backend.backend.odometry.keyframing.KeyframePolicy`
says so; it starts at the latest optimized pose composed with the odometry since the
previous keyframe and is linked to it by an odometry edge whose measurement is
``between(O_prev, O_now)`` and whose information comes from the interval covariance (see
:mod:`graph_slam_backend.backend.odometry.keyframing` for the three ``odometry_covariance`` modes
and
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

from typing import Any

import numpy as np

from graph_slam_backend.backend.counters import LOG, WarnOnce
from graph_slam_backend.backend.measurements import (
    INTERNAL_POSE,
    checked_covariance,
    covariance_message,
)
from graph_slam_backend.backend.odometry.keyframing import (
    IntervalCovariance,
    KeyframePolicy,
    motion_magnitude,
)
from graph_slam_backend.backend.odometry.relative_pose import REFERENCE, RELATIVE, Reference
from graph_slam_backend.backend.odometry.segments import (
    FaultLimits,
    HeldMessage,
    HeldRun,
    SegmentCause,
    StampOrder,
    classify_stamp,
    is_plausible_step,
    is_step_outlier,
    motion_onset_sigmas,
    segment_link_information,
    step_sigmas,
    step_size,
)
from graph_slam_backend.backend.odometry_history import format_stamp
from graph_slam_backend.backend.results import OdometryOutcome
from graph_slam_backend.backend.shared_state import BackendPart, SharedState
from graph_slam_backend.geometry import group
from graph_slam_backend.noise.propagation import parent_to_body_covariance, stddev_covariance
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.validation.pose import check_pose7, stamp_reason
from graph_slam_backend.validation.reasons import Reason

__all__ = ["OdometryIntake"]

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
        self.interval = IntervalCovariance(
            self.dim, config.odometry_covariance, stddev_covariance(config.odometry_stddev,
                                                                    self.dim),
            config.relative_covariance_floor,
        )
        self._internal_pose = INTERNAL_POSE[self.dim]
        self._reference = REFERENCE[self.dim]
        self._relative = RELATIVE[self.dim]
        self._warn_once = WarnOnce()
        self.last_stamp: int | None = None
        self.last_pose: np.ndarray | None = None
        self.last_cov_block: np.ndarray | None = None
        self.rel = np.zeros(group(self.dim).POSE_SIZE)
        self._kf_ref: Reference = ()
        self._restart_pending = False
        self._held: HeldRun | None = None
        self._last_ref: Reference = ()
        self._step_sigmas: float | None = None  # of the step last tested (_is_plausible)
        self._last_sigmas: float | None = None  # of the step into the last taken message
        self.reconfigure(config)

    def reconfigure(self, config: BackendConfig) -> None:
        """Take live parameter changes: keyframe policy, default covariance, fault limits."""
        super().reconfigure(config)
        self._policy = KeyframePolicy.from_config(config)
        self.default_cov = stddev_covariance(config.odometry_stddev, self.dim)
        self.interval.default_cov = self.default_cov.copy()
        self.interval.floor = float(config.relative_covariance_floor)
        self._faults = FaultLimits.from_config(config)
        self._link_info = segment_link_information(config, self._limits)

    # ----------------------------------------------------------------- rejections
    def reject(self, reason: str, message: str, detail: str | None = None) -> OdometryOutcome:
        """Count and log a rejected message."""
        self._counters.count(f"odometry_rejected_{reason}")
        LOG.warning("odometry rejected (%s): %s", reason, message)
        return OdometryOutcome(False, reason, detail=detail)

    def count_rejected(self, reason: str, message: str = "",
                       detail: str | None = None) -> OdometryOutcome:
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
            return self.reject(stamp_reason(stamp), f"stamp {format_stamp(stamp)} is not set")
        last = self.last_stamp
        stale = classify_stamp(stamp, last, self._faults.max_jump_ns) == StampOrder.STALE
        if stale and stamp != last:
            return self.reject(Reason.OUT_OF_ORDER,
                               f"stamp {format_stamp(stamp)} is not after {format_stamp(last)}")
        raw, detail, problem = check_pose7(pose7, cfg.max_translation)
        if stale:
            return self._duplicate(stamp, raw)
        if raw is None:
            return self.reject(Reason.INVALID_POSE, f"pose ({detail}): {problem}", detail)
        pose = self._internal_pose(raw)
        block = None
        if cfg.odometry_covariance != "fixed":
            block, outcome = self._covariance(cov6)
            if outcome is not None:
                return outcome
        message = HeldMessage(stamp, pose, block)
        if self._held is not None:
            return self._with_held(self._held, message)
        return self._consider(message)

    def _take(self, m: HeldMessage, segment: SegmentCause | None = None) -> OdometryOutcome:
        """Chain a message in (or start a segment at it): the accepted path."""
        self._counts["odometry_accepted"] += 1
        stamp, pose, block = m.stamp, m.pose, m.block
        keyframe = None
        newest = self._store.newest_stamp
        if newest is None:
            keyframe = self._first_keyframe(stamp, pose, block)
        elif self._restart_pending:
            self._restart(pose, block)
        elif segment is not None:
            keyframe = self._start_segment(m, segment)
        else:
            keyframe = self._advance(stamp - newest, stamp, pose, block)
        self._history.append(stamp, pose)
        self.last_stamp, self.last_pose, self.last_cov_block = stamp, pose, block
        self._last_ref = self._reference(pose.tolist())
        self._last_sigmas, self._step_sigmas = self._step_sigmas, None
        return OdometryOutcome(True, None, keyframe)

    # ----------------------------------------------------------------- faults
    def _duplicate(self, stamp: int, raw: np.ndarray | None) -> OdometryOutcome:
        """Reject a message with the latest stamp: a repeat, or a conflict (the first wins)."""
        pose = None if raw is None else self._internal_pose(raw)
        if pose is None or np.allclose(pose, self.last_pose, rtol=0.0, atol=1e-9):
            return self.reject(Reason.DUPLICATE_STAMP,
                               f"stamp {format_stamp(stamp)} is not after {format_stamp(stamp)}")
        self._counters.count(f"odometry_{Reason.DUPLICATE_STAMP_CONFLICT}")
        return self.reject(
            Reason.DUPLICATE_STAMP,
            f"stamp {format_stamp(stamp)} repeats the previous message with another pose "
            "(conflict); the first message is kept", Reason.DUPLICATE_STAMP_CONFLICT,
        )

    def _step(self, m: HeldMessage, reference: Reference) -> tuple[float, float]:
        """Distance (m) and angle (rad) of the step from ``reference`` to ``m``."""
        return motion_magnitude(self._relative(m.pose.tolist(), reference), self.dim)

    def _is_plausible(self, m: HeldMessage, reference: Reference, stamp: int,
                      previous: float | None) -> bool:
        """Whether the step from the message at ``stamp`` (``reference``) to ``m`` is plausible.

        ``previous``: how many sigmas the step before it was (see :func:`is_step_outlier`).
        """
        distance, angle = self._step(m, reference)
        self._step_sigmas = None if m.block is None else step_sigmas(
            distance, angle, m.block, self.dim
        )
        if is_step_outlier(self._step_sigmas, previous, self._faults):
            return False
        return is_plausible_step(distance, angle, m.stamp - stamp, self._faults)

    def _consider(self, m: HeldMessage, stamp_confirmed: bool = False) -> OdometryOutcome:
        """Take a message with no fault held, or hold it if it is a jump or a teleport."""
        last = self.last_stamp
        order = classify_stamp(m.stamp, last, self._faults.max_jump_ns)
        if order == StampOrder.STALE:  # a held message overtaken by the ones taken before it
            return self.reject(Reason.OUT_OF_ORDER, f"stamp {format_stamp(m.stamp)} is not after "
                               f"{format_stamp(last)}")
        if order == StampOrder.JUMP and not stamp_confirmed:
            LOG.warning(
                "odometry stamp jumps by %.3f s (stamp %s after %s): held until later "
                "messages confirm it", (m.stamp - last) * 1e-9, format_stamp(m.stamp),
                format_stamp(last),
            )
            return self._hold(HeldRun(Reason.STAMP_JUMP), m)
        if last is not None and not self._restart_pending and not self._is_plausible(
            m, self._last_ref, last, self._last_sigmas
        ):
            distance, angle = self._step(m, self._last_ref)
            LOG.warning(
                "odometry step of %s in %.3f s at stamp %s is implausible (max_linear_speed "
                "%g m/s, max_angular_speed %g rad/s, max_step_mahalanobis %g): held",
                step_size(distance, angle), (m.stamp - last) * 1e-9, format_stamp(m.stamp),
                self._faults.max_linear_speed, self._faults.max_angular_speed,
                self._faults.max_step_mahalanobis,
            )
            return self._hold(HeldRun(Reason.TELEPORT), m)
        return self._take(m)

    def _hold(self, run: HeldRun, m: HeldMessage) -> OdometryOutcome:
        run.messages.append(m)
        self._held = run
        self._note_held_reset(run)
        self._counters.count("odometry_held")
        return OdometryOutcome(False, Reason.HELD)

    def _with_held(self, run: HeldRun, m: HeldMessage) -> OdometryOutcome:
        """Handle a message while a fault is held: it contradicts, supports or replaces it."""
        jump = self._faults.max_jump_ns
        after_last = classify_stamp(m.stamp, self.last_stamp, jump) == StampOrder.IN_ORDER
        after_held = classify_stamp(m.stamp, run.last.stamp, jump) == StampOrder.IN_ORDER
        if run.reason == Reason.STAMP_JUMP:
            supports = after_held and not after_last
        else:  # the interval from the last taken message grows: follows the held one first
            supports = after_held and self._follows_held(run, m)
        if supports:
            run.messages.append(m)
            self._note_held_reset(run)
            if run.is_confirmed(self._faults.confirmations):
                return self._confirm(run)
            self._counters.count("odometry_held")
            return OdometryOutcome(False, Reason.HELD)
        self._drop(run)
        return self._consider(m)

    def _note_held_reset(self, run: HeldRun | None) -> None:
        """Tell the history the stamps of a held clock reset (closures may wait for it)."""
        held = None
        if run is not None and run.reason == Reason.STAMP_JUMP and self.last_stamp is not None \
                and run.messages[0].stamp < self.last_stamp:
            held = (run.messages[0].stamp, run.last.stamp)
        self._history.held_reset = held

    def _follows_held(self, run: HeldRun, m: HeldMessage) -> bool:
        """Whether ``m`` follows on from a held teleport (the speed limits, and the covariance).

        A step from the held message that is far outside its covariance does not support
        the teleport if ``m`` is plausible from the last taken message (a spike and its
        return); if it is not plausible from there either, the covariance test says nothing
        (a front-end whose covariance is tight for its motion) and the speed limits decide.
        """
        if not self._is_plausible(m, self._reference(run.last.pose.tolist()), run.last.stamp,
                                  None):
            return False
        if not is_step_outlier(self._step_sigmas, self._last_sigmas, self._faults):
            return True
        return not self._is_plausible(m, self._last_ref, self.last_stamp, self._last_sigmas)

    def _drop(self, run: HeldRun) -> None:
        """Reject the held messages: the fault was contradicted."""
        self._held = None
        self._note_held_reset(None)
        first, count = run.messages[0], len(run.messages)
        self._counters.count(f"odometry_rejected_{run.reason}", count)
        LOG.warning(
            "odometry rejected (%s): %d held message(s) from stamp %s contradicted by the "
            "next one", run.reason, count, format_stamp(first.stamp),
        )

    def _confirm(self, run: HeldRun) -> OdometryOutcome:
        """Take a confirmed fault's messages: a gap, a new segment, or (motion) as they came."""
        self._held = None
        self._note_held_reset(None)
        first, rest = run.messages[0], run.messages[1:]
        onset = None if run.reason != Reason.TELEPORT else motion_onset_sigmas(
            run, self._last_ref, self.last_stamp, self._faults, self.dim)
        if onset is not None:  # a turn on the spot or a start, under a tight covariance
            self._counters.count("odometry_motion_onsets")
            LOG.info("odometry step at stamp %s starts a motion (as many sigmas as the next "
                     "steps): taken", format_stamp(first.stamp))
            self._step_sigmas = onset
            outcome = self._take(first)
        elif run.reason == Reason.TELEPORT:
            outcome = self._take(first, SegmentCause.TELEPORT)
        elif first.stamp > self.last_stamp:
            LOG.warning("odometry stamp jump to %s confirmed: taken as a gap",
                        format_stamp(first.stamp))
            outcome = self._consider(first, stamp_confirmed=True)
        else:
            self._counters.count("odometry_clock_resets")
            if self._restart_pending:  # resumed with 'restart': the restart links it already
                self._history.mark_break(clock_reset=True)
                self._store.begin_epoch()
                outcome = self._take(first)
            else:
                outcome = self._take(first, SegmentCause.CLOCK_RESET)
        keyframe = outcome.keyframe
        for m in rest:
            outcome = self._with_held(self._held, m) if self._held else self._consider(m)
            keyframe = outcome.keyframe if outcome.keyframe is not None else keyframe
        outcome.keyframe = keyframe
        return outcome

    def _start_segment(self, m: HeldMessage, cause: SegmentCause) -> int:
        """Start a new segment at ``m``: a keyframe at the last trusted pose, weakly linked."""
        self._history.mark_break(clock_reset=cause == SegmentCause.CLOCK_RESET)
        if cause == SegmentCause.CLOCK_RESET:
            self._store.begin_epoch()
        index = self._store.add_segment_start(m.stamp, m.pose, self.rel.copy(), self._link_info)
        self._start_interval(m.pose, m.block)
        self._counters.count("keyframes")
        self._counters.count("odometry_segments")
        self._counters.count(f"odometry_segments_{cause}")
        LOG.warning(
            "odometry %s confirmed at stamp %s: new trajectory segment from keyframe %d, "
            "weakly linked to keyframe %d", cause, format_stamp(m.stamp), index, index - 1,
        )
        return index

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
        self._warn_once("odometry_all_zero", "odometry covariance is all zero (unknown): using "
                        "odometry_stddev for the edges concerned (warned once)")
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

    def _advance(self, elapsed: int, stamp: int, pose: np.ndarray,
                 block: np.ndarray | None) -> int | None:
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

    def _add_keyframe(self, stamp: int, pose: np.ndarray, block: np.ndarray | None,
                      rel: np.ndarray) -> int:
        cov, defaulted = self.interval.covariance(rel)
        if defaulted:
            self._counters.count("odometry_default_covariance")
        index = self._store.add_with_covariance(stamp, pose, rel, cov)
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

    def state(self) -> dict[str, Any]:
        """Return what a save keeps of the intake (JSON-ready); :meth:`restore` takes it back.

        The latest accepted message (stamp, pose, covariance block), the motion since the
        last keyframe and the interval covariance accumulated over it.
        """
        last = None
        if self.last_stamp is not None:
            block = self.last_cov_block
            last = {"stamp_ns": self.last_stamp, "pose": self.last_pose.tolist(),
                    "covariance_block": None if block is None else block.tolist()}
        return {"last_odometry": last, "relative_since_keyframe": np.asarray(self.rel).tolist(),
                "interval": self.interval.state()}

    def restore(self, state: dict[str, Any]) -> None:
        """Take :meth:`state` back, after the keyframe store took its own (see :meth:`resume`)."""
        last = state["last_odometry"]
        if last is not None and self._store.size:
            self.resume(last, state["relative_since_keyframe"], state["interval"])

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
        self._last_ref = self._reference(self.last_pose.tolist())
        self._kf_ref = self._reference(self._store.odometry.view()[-1].tolist())
        self._history.continue_epochs(self._store.epoch_count)
        if self.config.resume_odometry == "continue":
            self.rel = np.asarray(relative, dtype=float)
            self.interval.restore(interval)
            self._history.append(self.last_stamp, self.last_pose)
        else:
            self._restart_pending = True
            self.rel = group(self.dim).identity()
