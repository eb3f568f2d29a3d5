"""Feeding a :class:`~graph_slam_backend.backend.session.Session` odometry in batches.

:func:`odometry_batch` is :meth:`Session.odometry` on each of many messages in turn, the
back-end taking them in one :meth:`~graph_slam_backend.backend.facade.Backend.add_odometry_batch`
(bulk replay; the node gets one message per callback and keeps :meth:`Session.odometry`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from graph_slam_backend.backend.outcomes import OdometryOutcome
from graph_slam_backend.backend.session import Session

__all__ = ["odometry_batch"]


def odometry_batch(
    session: Session, stamps_ns: Any, poses7: Any, covariances: Any = None,
    frame_ids: Any = None, child_frame_ids: Any = None,
    each: Callable[[int, OdometryOutcome], None] | None = None,
) -> list[OdometryOutcome]:
    """Take many odometry messages through ``session``, in order, as :meth:`Session.odometry`.

    Arguments as :meth:`Backend.add_odometry_batch`.  ``each(i, outcome)`` runs after message
    ``i``'s bookkeeping (the caller's per-message step, e.g. publishing due outputs); the
    back-end is then already past the whole batch, so it must not read it.  Per-message
    corrected poses (``pose_per_message``) read it: then the messages go through
    :meth:`Session.odometry` one at a time.
    """
    config = session.config
    if config.outputs_on_input and config.pose_per_message:
        outcomes = []
        for i, stamp in enumerate(stamps_ns):
            outcomes.append(session.odometry(
                int(stamp), poses7[i], None if covariances is None else covariances[i],
                None if frame_ids is None else frame_ids[i],
                None if child_frame_ids is None else child_frame_ids[i]))
            if each is not None:
                each(i, outcomes[-1])
        return outcomes
    outcomes = session.backend.add_odometry_batch(stamps_ns, poses7, covariances, frame_ids,
                                                  child_frame_ids)
    for i, outcome in enumerate(outcomes):
        session.odometry_taken(int(stamps_ns[i]), poses7[i], outcome)
        if each is not None:
            each(i, outcome)
    return outcomes
