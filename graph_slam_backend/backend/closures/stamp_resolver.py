"""Which keyframe and which odometry pose a loop closure's stamp is: :meth:`StampResolver.locate`.

A closure stamp ``t`` of clock epoch ``e`` is *located* at the keyframe it goes to
(:func:`~.anchoring.keyframe_near`: the nearest one in its epoch and trajectory segment,
up to a horizon after ``t`` for the newer stamp) and at the odometry pose ``O(t)`` there:
the keyframe's own pose at its own stamp (exact even after the history dropped it), else
the odometry history's, interpolated between the bracketing messages but never across a
gap longer than ``max_interpolation_gap`` nor across a trajectory break.  A stamp that
cannot be located raises :class:`Unlocated`, whose ``stage`` says why:

* ``too_old``: not a keyframe stamp, and older than the history keeps in its epoch (or its
  epoch's history is gone); ``oldest`` is the oldest stamp kept there;
* ``no_keyframe``: no keyframe in the stamp's trajectory segment (it lies before a break's
  first keyframe);
* ``no_pose``: the keyframe is known (``keyframe``) but the history cannot give the pose
  at the stamp (``cause``, the history's
  :class:`~graph_slam_backend.backend.odometry_history.StampOutOfRange`).

The closure book turns the reasons into rejections, in the order a closure's checks run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_slam_backend.backend.closures.anchoring import keyframe_near
from graph_slam_backend.backend.keyframe_store import KeyframeStore
from graph_slam_backend.backend.odometry_history import OdometryHistory, StampOutOfRange
from graph_slam_backend.backend.shared_state import nanoseconds_or_none
from graph_slam_backend.params.config import BackendConfig

__all__ = ["Located", "StampResolver", "Unlocated"]


@dataclass(frozen=True)
class Located:
    """A stamp's keyframe and the odometry pose at the stamp (odom frame)."""

    keyframe: int
    pose: np.ndarray


class Unlocated(Exception):
    """A stamp that has no keyframe and odometry pose, and why (see the module docstring)."""

    TOO_OLD = "too_old"
    NO_KEYFRAME = "no_keyframe"
    NO_POSE = "no_pose"

    def __init__(self, stage: str, stamp: int, oldest: int | None = None,
                 keyframe: int | None = None, cause: StampOutOfRange | None = None) -> None:
        super().__init__(f"stamp {stamp}: {stage}")
        self.stage = stage
        self.stamp = stamp
        self.oldest = oldest
        self.keyframe = keyframe
        self.cause = cause


class StampResolver:
    """Locates closure stamps on the keyframe store and the odometry history.

    Parameters
    ----------
    store, history
        The back-end's keyframes and odometry history (read only).
    config
        ``max_interpolation_gap`` (live: :meth:`reconfigure`).
    """

    def __init__(self, store: KeyframeStore, history: OdometryHistory,
                 config: BackendConfig) -> None:
        self._store = store
        self._history = history
        self.reconfigure(config)

    def reconfigure(self, config: BackendConfig) -> None:
        """Take live parameter changes (``max_interpolation_gap``)."""
        self._max_gap_ns = nanoseconds_or_none(config.max_interpolation_gap)

    def check_age(self, stamp: int, epoch: int | None) -> None:
        """Raise :class:`Unlocated` (``too_old``) if ``stamp`` can already never be located.

        A keyframe stamp always can; another one only while the history keeps its epoch
        from before it.  ``epoch`` ``None`` (not resolved yet) or no keyframe: no verdict.
        """
        if not self._store.size or epoch is None:
            return
        if self._store.is_keyframe_stamp(stamp, epoch):
            return
        oldest = self._history.oldest_in(epoch)
        gone = oldest is None and epoch < self._history.epoch
        if (oldest is not None and stamp < oldest) or gone:
            raise Unlocated(Unlocated.TOO_OLD, stamp, oldest=oldest)

    def keyframe(self, stamp: int, epoch: int, horizon: int | None = None) -> int:
        """Return the keyframe ``stamp`` goes to; raises :class:`Unlocated` (``no_keyframe``)."""
        k = keyframe_near(self._store, self._history, stamp, epoch, horizon)
        if k is None:
            raise Unlocated(Unlocated.NO_KEYFRAME, stamp)
        return k

    def pose(self, stamp: int, keyframe: int, epoch: int) -> np.ndarray:
        """Odometry pose at ``stamp`` (``keyframe``'s own at its stamp, else the history's).

        Raises :class:`Unlocated` (``no_pose``) where the history cannot interpolate.
        """
        exact = self._store.exact_odometry(stamp, keyframe)
        if exact is not None:
            return exact
        try:
            return self._history.lookup(stamp, self._max_gap_ns, epoch)
        except StampOutOfRange as exc:
            raise Unlocated(Unlocated.NO_POSE, stamp, keyframe=keyframe, cause=exc) from exc

    def locate(self, stamp: int, epoch: int, horizon: int | None = None,
               check_age: bool = True) -> Located:
        """Locate ``stamp`` of clock ``epoch``: its keyframe and the odometry pose there.

        ``horizon`` as in :func:`~.anchoring.keyframe_near` (the newer stamp's anchor);
        ``check_age``: first :meth:`check_age` (the older stamp).  Raises
        :class:`Unlocated`, its stages in that order.
        """
        if check_age:
            self.check_age(stamp, epoch)
        k = self.keyframe(stamp, epoch, horizon)
        return Located(k, self.pose(stamp, k, epoch))
