"""Settings of writing a bag from a pose graph (:class:`MakeBagConfig`) and their timing."""

from __future__ import annotations

import math
from dataclasses import dataclass

from graph_slam_backend.bags.replay.replay_params import ReplayTopics

__all__ = ["NS", "MakeBagConfig"]

#: Nanoseconds per second.
NS = 1_000_000_000

#: The bag's topics default to replay's inputs, so a made bag replays as it is.
_REPLAY_INPUTS = ReplayTopics()


@dataclass
class MakeBagConfig:
    """Settings of :func:`~graph_slam_backend.bags.simulated.make_bag.write_bag`.

    Attributes
    ----------
    rate_hz
        Odometry message rate (Hz).
    node_period_s
        Time between graph nodes (s).  ``None``: ``duration_s / (N - 1)`` if a duration is
        given, else 1 s.
    duration_s
        Duration of the bag (s); with ``--simulate`` it sets the number of poses.
    closure_delay_s
        A loop closure is recorded this long after its newer stamp (s).
    wrong_closure_fraction
        Fraction of loop closures replaced by wrong ones.
    odometry_covariance
        ``'delta'`` or ``'absolute'`` (see :mod:`graph_slam_backend.bags.simulated.make_bag`).
    seed
        Random seed (simulation, closure stamps, wrong closures).
    start_time_s
        Stamp of node 0 (s).
    ground_truth_format
        ``'poses'`` (PoseStamped stream) or ``'path'`` (one nav_msgs/Path).
    odometry_topic, loop_closure_topic, ground_truth_topic
        Topic names (default: replay's inputs, :class:`~.replay_params.ReplayTopics`).
    odom_frame, base_frame, map_frame
        Frame ids (ground truth is written in ``map_frame``).
    """

    rate_hz: float = 10.0
    node_period_s: float | None = None
    duration_s: float | None = None
    closure_delay_s: float = 0.5
    wrong_closure_fraction: float = 0.0
    odometry_covariance: str = "delta"
    seed: int = 0
    start_time_s: float = 1000.0
    ground_truth_format: str = "poses"
    odometry_topic: str = _REPLAY_INPUTS.odometry
    loop_closure_topic: str = _REPLAY_INPUTS.loop_closure
    ground_truth_topic: str = _REPLAY_INPUTS.ground_truth
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    map_frame: str = "map"

    def __post_init__(self) -> None:
        """Check the values.

        Raises
        ------
        ValueError
            If a value is out of range or not one of the allowed names.
        """
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.node_period_s is not None and not self.node_period_s > 0:
            raise ValueError(f"node_period_s must be > 0, got {self.node_period_s}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if not self.closure_delay_s >= 0:
            raise ValueError(f"closure_delay_s must be >= 0, got {self.closure_delay_s}")
        if not 0.0 <= self.wrong_closure_fraction <= 1.0:
            raise ValueError(
                f"wrong_closure_fraction must be in [0, 1], got {self.wrong_closure_fraction}"
            )
        if self.odometry_covariance not in ("delta", "absolute"):
            raise ValueError(
                f"odometry_covariance must be delta or absolute, got {self.odometry_covariance!r}"
            )
        if self.ground_truth_format not in ("poses", "path"):
            raise ValueError(
                f"ground_truth_format must be poses or path, got {self.ground_truth_format!r}"
            )

    def node_period_ns(self, num_poses: int) -> int:
        """Time between graph nodes (ns).

        Parameters
        ----------
        num_poses
            Number of nodes of the graph.

        Returns
        -------
        int
            :attr:`node_period_s`; else :attr:`duration_s` ``/ (N - 1)``; else 1 s.

        Raises
        ------
        ValueError
            If the period rounds to 0 ns.
        """
        if self.node_period_s is not None:
            period = self.node_period_s
        elif self.duration_s is not None and num_poses > 1:
            period = self.duration_s / (num_poses - 1)
        else:
            period = 1.0
        period_ns = int(round(period * NS))
        if period_ns <= 0:
            raise ValueError(f"node period {period} s is too short")
        return period_ns

    def messages_per_node(self, node_period_ns: int) -> int:
        """Odometry messages per node interval, ``round(rate * period)``, at least 1."""
        return max(1, int(round(self.rate_hz * node_period_ns / NS)))

    @property
    def start_time_ns(self) -> int:
        """Stamp of node 0 (ns)."""
        return int(round(self.start_time_s * NS))

    @property
    def closure_delay_ns(self) -> int:
        """Delay between a closure's newer stamp and its record time (ns)."""
        return int(round(self.closure_delay_s * NS))
