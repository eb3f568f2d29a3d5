"""Clock and odometry faults, and the trajectory segments they start.

The odometry intake (:mod:`.intake`) runs every accepted-looking message through two checks
before it is chained into the graph; this module holds their rules, the run of messages
held while a fault waits for confirmation, and the weak link of a new segment.

Stamp jumps
-----------
With ``J = max_stamp_jump`` and ``t_last`` the previous taken message, a stamp ``t`` is

* *in order* if ``t_last < t <= t_last + J``;
* *stale* if ``t_last - J <= t <= t_last`` (``duplicate_stamp``, or
  ``duplicate_stamp_conflict`` when the pose differs, the first message winning, or
  ``out_of_order``: rejected at once, as before);
* a *jump* otherwise (a clock glitch, a second publisher, a clock reset).

A jump is held.  A later message in order with ``t_last`` contradicts it: the held messages
are dropped (``odometry_rejected_stamp_jump``) and mapping goes on with the old clock.  A
run of ``stamp_jump_confirmations`` messages each in order with the previous held one
confirms it: a forward jump is then taken as a gap in the odometry, a backward jump (clock
reset) starts a new segment in a new clock epoch.  A wrong stamp is therefore never taken:
it cannot make every later message ``out_of_order``, nor be saved as the latest stamp.

Odometry steps
--------------
A step from the previous taken message is implausible if it moves faster than
``max_linear_speed`` or turns faster than ``max_angular_speed`` (the interval is taken as at
least :data:`MIN_STEP_INTERVAL_NS`, for stamp jitter), or if it is more than
``max_step_mahalanobis`` standard deviations of the message's own covariance
(:func:`step_sigmas`, and :data:`STEP_SIGMA_RATIO` times the previous step's, see
:func:`is_step_outlier`: catches a jump at a low odometry rate, where the speed limits do
not; with ``odometry_covariance: absolute`` the covariance is the pose's, a looser bound).
It is held the same way: a next message plausible from the previous taken one makes it a
spike, dropped (``odometry_rejected_teleport``); a run of ``stamp_jump_confirmations`` messages each
plausible from the previous held one makes it a persistent jump of the odometry (a scan
matcher that jumped, an odometry restart): a new segment starts at the first held message,
and nothing is chained through the jump.  A step held by the covariance test alone (within
the speed limits) whose confirming steps are as many sigmas is the start of a motion the
covariance is tight for (a turn on the spot, a start from standstill;
:func:`is_change_of_motion`): the held messages are then chained in as they came
(``odometry_motion_onsets``).

Segments
--------
A segment has no trusted odometry link to the one before.  Its first keyframe starts at the
last trusted pose (the last keyframe's estimate composed with the odometry up to the last
taken message) and is linked to the last keyframe by a ``SEGMENT_LINK`` edge
(:class:`~graph_slam_backend.graph.pose_graph.EdgeKind`) with that measurement and the very
weak information of ``segment_link_stddev``: the problem stays well posed and the path
continues, and loop closures between segments align them (the link gives way).  The link is
never a consistency-gate candidate nor counted as a loop closure; robust kernels treat it as
odometry (none by default; a kernel on the odometry would only weaken it further).  The
odometry history is cut at a segment start (``OdometryHistory.mark_break``) so that no closure is
re-anchored by interpolating across it.  Counters: ``odometry_segments`` and
``odometry_segments_<cause>`` (``teleport``, ``clock_reset``), ``odometry_held``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from graph_slam_backend.backend.measurements import edge_information
from graph_slam_backend.backend.odometry.keyframing import motion_magnitude
from graph_slam_backend.backend.odometry.relative_pose import REFERENCE, RELATIVE, Reference
from graph_slam_backend.noise.information import CovarianceLimits
from graph_slam_backend.noise.propagation import stddev_covariance
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.validation.reasons import Reason

__all__ = [
    "MIN_STEP_INTERVAL_NS",
    "STEP_SIGMA_RATIO",
    "FaultLimits",
    "HeldMessage",
    "HeldRun",
    "SegmentCause",
    "StampOrder",
    "classify_stamp",
    "is_change_of_motion",
    "is_plausible_step",
    "is_step_outlier",
    "motion_onset_sigmas",
    "segment_link_information",
    "step_sigmas",
]

#: Shortest interval (ns) the speed limits are applied over (stamp jitter, two publishers).
MIN_STEP_INTERVAL_NS = 50_000_000
#: A step beyond ``max_step_mahalanobis`` is an outlier only if it is also this many times
#: the previous step's sigmas (a front-end whose covariance is tight for its motion).
STEP_SIGMA_RATIO = 4.0


class StampOrder(StrEnum):
    """How a stamp relates to the previous one (see the module docstring)."""

    IN_ORDER = "in_order"
    STALE = "stale"
    JUMP = "jump"


class SegmentCause(StrEnum):
    """Why a new segment started (the counter suffix ``odometry_segments_<cause>``)."""

    TELEPORT = "teleport"
    CLOCK_RESET = "clock_reset"


@dataclass(frozen=True)
class FaultLimits:
    """The fault thresholds of the configuration, in the units the checks use."""

    max_jump_ns: int
    confirmations: int
    max_linear_speed: float
    max_angular_speed: float
    max_step_mahalanobis: float = math.inf

    @classmethod
    def from_config(cls, config: BackendConfig) -> FaultLimits:
        """Read ``max_stamp_jump``, ``stamp_jump_confirmations`` and the step limits."""
        return cls(
            int(round(config.max_stamp_jump * 1e9)), int(config.stamp_jump_confirmations),
            float(config.max_linear_speed), float(config.max_angular_speed),
            float(config.max_step_mahalanobis),
        )


def classify_stamp(stamp: int, last: int | None, max_jump_ns: int) -> StampOrder:
    """Classify ``stamp`` against the previous stamp ``last`` (``None``: in order)."""
    if last is None:
        return StampOrder.IN_ORDER
    if stamp <= last:
        return StampOrder.STALE if last - stamp <= max_jump_ns else StampOrder.JUMP
    return StampOrder.IN_ORDER if stamp - last <= max_jump_ns else StampOrder.JUMP


def is_plausible_step(distance: float, angle: float, interval_ns: int, limits: FaultLimits) -> bool:
    """Whether a step of ``distance`` (m) and ``angle`` (rad) fits the speed limits."""
    seconds = max(interval_ns, MIN_STEP_INTERVAL_NS) * 1e-9
    return distance <= limits.max_linear_speed * seconds and (
        angle <= limits.max_angular_speed * seconds
    )


def is_step_outlier(sigmas: float | None, previous: float | None, limits: FaultLimits) -> bool:
    """Whether a step of ``sigmas`` (:func:`step_sigmas`) is far outside its covariance.

    Beyond ``max_step_mahalanobis`` and more than :data:`STEP_SIGMA_RATIO` times the step
    before it (``previous``; ``None``, e.g. the first step or one without a covariance:
    never): a front-end whose covariance is tight for its motion makes every step many
    sigmas, and holding them all would drop the whole run.
    """
    if sigmas is None or previous is None:
        return False
    return sigmas > limits.max_step_mahalanobis and sigmas > STEP_SIGMA_RATIO * previous


def is_change_of_motion(held: float | None, following: list[float | None]) -> bool:
    """Whether a step held by :func:`is_step_outlier` alone was the start of a motion.

    ``held``: the held step's sigmas; ``following``: the sigmas of each confirming step
    (from the message before it).  A jump of the odometry stands out from the steps after
    it as well as from the step before it; a turn on the spot or a start from standstill,
    under a covariance that is tight for that motion, is followed by steps as many sigmas
    (within :data:`STEP_SIGMA_RATIO`).  Unknown sigmas (no covariance): never.
    """
    if held is None or not following or any(f is None for f in following):
        return False
    return held <= STEP_SIGMA_RATIO * max(following)


def step_sigmas(distance: float, angle: float, block: np.ndarray, dim: int) -> float:
    """How many standard deviations of its own covariance ``block`` a step is.

    ``max(distance / sqrt(tr C_t), angle / sqrt(tr C_r))`` over the translational and the
    rotational block of the validated covariance (ROS order): a lower bound of the step's
    Mahalanobis distance ``sqrt(e^T C^-1 e)`` (``e^T C^-1 e >= |e_t|^2 / lambda_max(C_t)``
    and ``lambda_max <= trace``), independent of the frame the covariance is expressed in
    and a handful of float operations per message.  A zero variance sum counts as no bound.
    """
    diagonal = block.diagonal().tolist()
    split = 2 if dim == 2 else 3
    sigmas = 0.0
    for size, trace in ((distance, sum(diagonal[:split])), (angle, sum(diagonal[split:]))):
        if trace > 0.0:
            sigmas = max(sigmas, size / math.sqrt(trace))
    return sigmas


@dataclass(frozen=True)
class HeldMessage:
    """A validated odometry message waiting for a fault to be confirmed or contradicted."""

    stamp: int
    pose: np.ndarray
    block: np.ndarray | None


@dataclass
class HeldRun:
    """The messages held since a fault, oldest first.

    Attributes
    ----------
    reason
        ``Reason.STAMP_JUMP`` or ``Reason.TELEPORT``: what the fault is, and the rejection
        reason of the messages if it is contradicted.
    messages
        The held messages (the first one is the fault).
    """

    reason: Reason
    messages: list[HeldMessage] = field(default_factory=list)

    @property
    def last(self) -> HeldMessage:
        """The newest held message."""
        return self.messages[-1]

    def is_confirmed(self, confirmations: int) -> bool:
        """Whether enough messages followed on from the fault."""
        return len(self.messages) > confirmations


def motion_onset_sigmas(run: HeldRun, last_ref: Reference, last_stamp: int,
                        limits: FaultLimits, dim: int) -> float | None:
    """Return the held step's sigmas if a confirmed teleport ``run`` is a change of motion.

    Within the speed limits from the last taken message (``last_ref``, at ``last_stamp``)
    and :func:`is_change_of_motion` over the confirming steps; else ``None`` (a jump).
    """
    relative, reference = RELATIVE[dim], REFERENCE[dim]
    first = run.messages[0]
    distance, angle = motion_magnitude(relative(first.pose.tolist(), last_ref), dim)
    if first.block is None or not is_plausible_step(distance, angle, first.stamp - last_stamp,
                                                    limits):
        return None
    following = [None if m.block is None else step_sigmas(
        *motion_magnitude(relative(m.pose.tolist(), reference(before.pose.tolist())), dim),
        m.block, dim) for before, m in zip(run.messages, run.messages[1:], strict=False)]
    held = step_sigmas(distance, angle, first.block, dim)
    return held if is_change_of_motion(held, following) else None


def segment_link_information(
    config: BackendConfig, limits: CovarianceLimits
) -> np.ndarray:
    """Information of a segment link, from ``segment_link_stddev``."""
    cov = stddev_covariance(config.segment_link_stddev, config.dim)
    return edge_information(cov, config.dim, limits, "segment_link_stddev")


def step_size(distance: float, angle: float) -> str:
    """Describe a step for a log message."""
    return f"{distance:.3g} m, {math.degrees(angle):.3g} deg"
