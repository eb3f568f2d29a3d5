"""What the parts of one back-end state share, and the base class that unpacks it.

The odometry intake, the loop-closure book and the optimization cycle all work on the same
configuration, keyframe store, odometry history, counters and covariance limits;
:class:`SharedState` holds one set of them (made fresh at construction and at every
:meth:`~graph_slam_backend.backend.facade.Backend.reset`) and :class:`BackendPart` gives each
part the same attribute names for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from graph_slam_backend.backend.counters import Counters
from graph_slam_backend.backend.keyframe_store import KeyframeStore
from graph_slam_backend.backend.measurements import CovarianceRules
from graph_slam_backend.backend.odometry_history import OdometryHistory
from graph_slam_backend.geometry import group
from graph_slam_backend.noise.information import CovarianceLimits
from graph_slam_backend.params.config import BackendConfig

__all__ = ["BackendPart", "SharedState", "nanoseconds_or_none"]


def nanoseconds_or_none(seconds: float) -> int | None:
    """``seconds`` as integer nanoseconds; ``None`` for ``inf`` (no limit)."""
    return None if math.isinf(seconds) else int(round(seconds * 1e9))


@dataclass(frozen=True)
class SharedState:
    """The state the back-end's parts share.

    Attributes
    ----------
    config
        The back-end's configuration.
    keyframes
        Keyframes and the pose graph.
    history
        The recent odometry (re-anchoring of loop closure stamps).
    counters
        The back-end's counters (kept across resets: passed in, not made here).
    limits
        Variance bounds applied to input covariances.
    """

    config: BackendConfig
    keyframes: KeyframeStore
    history: OdometryHistory
    counters: Counters
    limits: CovarianceLimits

    @classmethod
    def fresh(cls, config: BackendConfig, counters: Counters) -> SharedState:
        """Create an empty keyframe store and odometry history for ``config``."""
        max_age = config.odometry_history_seconds
        history = OdometryHistory(
            group(config.dim).POSE_SIZE,
            config.odometry_history_size,
            nanoseconds_or_none(max_age),
        )
        limits = CovarianceLimits(config.min_variance, config.max_variance)
        store = KeyframeStore(config.dim, CovarianceRules.from_config(config), counters)
        return cls(config, store, history, counters, limits)


class BackendPart:
    """Base of the back-end's parts: the shared state under the same attribute names.

    Parameters
    ----------
    shared
        The state of the back-end this part belongs to.
    """

    def __init__(self, shared: SharedState) -> None:
        self.config = shared.config
        self.dim = shared.config.dim
        self._store = shared.keyframes
        self._history = shared.history
        self._counters = shared.counters
        self._limits = shared.limits

    def reconfigure(self, config: BackendConfig) -> None:
        """Take a configuration that differs in live fields only (:mod:`.live_config`).

        Parts that derive values from the configuration at construction derive them again
        here (they extend this method).
        """
        self.config = config
        self._limits = CovarianceLimits(config.min_variance, config.max_variance)
