"""How a :class:`~graph_slam_backend.session.driver.Session` paces its outputs, and which.

Message-triggered outputs are coalesced (:data:`PUBLISH_MIN_INTERVAL_S`,
:data:`PUBLISH_MAX_DUTY`, :data:`PUBLISH_MAX_BYTES_PER_S`, :class:`SessionConfig`); the
session hands them out as :class:`Outputs`.
"""

from __future__ import annotations

from dataclasses import dataclass

from graph_slam_backend.backend import CorrectedPose

__all__ = ["PUBLISH_MAX_BYTES_PER_S", "PUBLISH_MAX_DUTY", "PUBLISH_MIN_INTERVAL_S", "Outputs",
           "SessionConfig"]

#: Message-triggered outputs are coalesced to at most one per this interval (optimizations,
#: resets and loads always publish at once) ...
PUBLISH_MIN_INTERVAL_S = 0.05
#: ... and to at most this fraction of the time (a big graph's Path and markers take a while
#: to build, and the node's worker shares the interpreter with the subscriptions).
PUBLISH_MAX_DUTY = 0.2
#: ... and to at most this many bytes a second on the wire: the ``Path`` and markers of a
#: 100,000-keyframe map are 16.5 MB (``bench/bench_outputs.py``), cheap to build as CDR
#: bytes but not to send or to draw, so they go out every 2 s at that size (every 0.17 s
#: at 10,000 keyframes); an optimization still publishes at once.
PUBLISH_MAX_BYTES_PER_S = 8e6


@dataclass(frozen=True)
class SessionConfig:
    """How a :class:`Session` paces its outputs.

    Attributes
    ----------
    publish_min_interval_s
        Message-triggered outputs at most once per this interval (seconds of the caller's
        clock).
    publish_max_duty
        And at most this fraction of the time, from the publication times reported to
        :meth:`Session.published` (a caller on bag time reports 0: interval only).
    publish_max_bytes_per_s
        And at most this rate of the sizes reported to :meth:`Session.published`.
    outputs_on_input
        Messages make outputs due (the node); ``False``: only optimizations do (replay's
        ``--outputs optimizations``).
    pose_per_message
        ``corrected_pose`` is not coalesced: one per accepted odometry message (decimated to
        ``corrected_pose_max_rate``), computed when the message is taken and handed out in
        :attr:`Outputs.poses` (the node); ``False``: the latest pose with the coalesced
        outputs (:attr:`Outputs.pose`).
    """

    publish_min_interval_s: float = PUBLISH_MIN_INTERVAL_S
    publish_max_duty: float = PUBLISH_MAX_DUTY
    publish_max_bytes_per_s: float = PUBLISH_MAX_BYTES_PER_S
    outputs_on_input: bool = True
    pose_per_message: bool = False

    def __post_init__(self) -> None:
        if not self.publish_min_interval_s >= 0.0:
            raise ValueError(f"publish_min_interval_s must be >= 0, got "
                             f"{self.publish_min_interval_s!r}")
        if not 0.0 < self.publish_max_duty <= 1.0:
            raise ValueError(f"publish_max_duty must be in (0, 1], got {self.publish_max_duty!r}")
        if not self.publish_max_bytes_per_s > 0.0:
            raise ValueError(f"publish_max_bytes_per_s must be > 0, got "
                             f"{self.publish_max_bytes_per_s!r}")


@dataclass(frozen=True)
class Outputs:
    """Which outputs to publish.

    Attributes
    ----------
    graph
        ``optimized_path`` and ``graph_markers``.
    pose
        ``corrected_pose`` (the latest).  ``map_to_odom`` goes with either.
    poses
        Corrected poses, one per odometry message (:attr:`SessionConfig.pose_per_message`).
    """

    graph: bool = False
    pose: bool = False
    poses: tuple[CorrectedPose, ...] = ()

    def __bool__(self) -> bool:
        return self.graph or self.pose or bool(self.poses)
