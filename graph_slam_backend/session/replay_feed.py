"""Feeding a :class:`~graph_slam_backend.session.driver.Session` odometry in batches.

:func:`odometry_batch` is :meth:`Session.odometry` on each of many messages in turn, the
back-end taking them in one :meth:`~graph_slam_backend.backend.facade.Backend.add_odometry_batch`
(bulk replay; the node gets one message per callback and keeps :meth:`Session.odometry`).
:func:`paced_odometry_batch` also takes the outputs due after each message, as a caller that
records them without building messages (replay with no output bag) does, and keeps the
session's bookkeeping of the whole batch in one call (:meth:`Session.odometry_run_taken`).
:func:`paced_inputs_batch` is that with the loop closures that arrived among the messages
(:meth:`~graph_slam_backend.backend.facade.Backend.add_prepared_inputs`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from graph_slam_backend.backend import ClosureOutcome, OdometryOutcome
from graph_slam_backend.backend.odometry.run_intake import OdometryBatch
from graph_slam_backend.session.driver import Session
from graph_slam_backend.session.output_pacing import Outputs

__all__ = ["odometry_batch", "paced_inputs_batch", "paced_odometry_batch", "per_message_poses"]


def _one_by_one(session: Session, stamps_ns: Any, poses7: Any, covariances: Any,
                frame_ids: Any, child_frame_ids: Any,
                each: Callable[[int, OdometryOutcome], None]) -> list[OdometryOutcome]:
    """:meth:`Session.odometry` on each message, ``each(i, outcome)`` after it."""
    outcomes = []
    for i, stamp in enumerate(stamps_ns):
        outcomes.append(session.odometry(
            int(stamp), poses7[i], None if covariances is None else covariances[i],
            None if frame_ids is None else frame_ids[i],
            None if child_frame_ids is None else child_frame_ids[i]))
        each(i, outcomes[-1])
    return outcomes


def per_message_poses(session: Session) -> bool:
    """Whether the session computes a corrected pose at each message (reads the back-end)."""
    return session.config.outputs_on_input and session.config.pose_per_message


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
    if per_message_poses(session):
        return _one_by_one(session, stamps_ns, poses7, covariances, frame_ids,
                           child_frame_ids, each or (lambda _i, _outcome: None))
    outcomes = session.backend.add_odometry_batch(stamps_ns, poses7, covariances, frame_ids,
                                                  child_frame_ids)
    if each is None:
        session.odometry_run_taken(stamps_ns, poses7, outcomes)
        return outcomes
    for i, outcome in enumerate(outcomes):
        session.odometry_taken(int(stamps_ns[i]), poses7[i], outcome)
        each(i, outcome)
    return outcomes


def paced_odometry_batch(
    session: Session, stamps_ns: Any, poses7: Any, covariances: Any,
    frame_ids: Any, child_frame_ids: Any, arrivals_ns: Sequence[int],
    prepared: OdometryBatch | None = None,
) -> tuple[list[OdometryOutcome], list[tuple[int, Outputs]]]:
    """:func:`odometry_batch`, taking the outputs due after each message at its arrival.

    After message ``i`` the outputs due at ``arrivals_ns[i]`` (:meth:`Session.outputs_due`)
    are taken and reported published then (:meth:`Session.take_outputs`,
    :meth:`Session.published` with no build time).  ``prepared``: the same messages from
    :meth:`~graph_slam_backend.backend.facade.Backend.prepare_odometry_batch` (prepared
    with more messages around them), so that they are not prepared again.

    Returns
    -------
    outcomes : list of OdometryOutcome
        One per message.
    publications : list of (int, Outputs)
        The message after which outputs were taken, and what was taken.
    """
    if not per_message_poses(session):
        backend = session.backend
        outcomes = backend.add_odometry_batch(
            stamps_ns, poses7, covariances, frame_ids, child_frame_ids,
        ) if prepared is None else backend.add_prepared_odometry(prepared)
        return outcomes, session.odometry_run_taken(stamps_ns, poses7, outcomes, arrivals_ns)
    publications: list[tuple[int, Outputs]] = []

    def take_due(i: int, _outcome: OdometryOutcome) -> None:
        if session.outputs_due(arrivals_ns[i]):
            publications.append((i, session.take_outputs()))
            session.published(arrivals_ns[i])

    return _one_by_one(session, stamps_ns, poses7, covariances, frame_ids, child_frame_ids,
                       take_due), publications


def paced_inputs_batch(
    session: Session, stamps_ns: Sequence[int], batch: OdometryBatch,
    arrivals_ns: Sequence[int], closures: Sequence[tuple[int, int, int, Any, Any, int]],
) -> tuple[list[OdometryOutcome], list[ClosureOutcome], list[tuple[int, Outputs]]]:
    """:func:`paced_odometry_batch` of a prepared batch with the closures among its messages.

    ``closures``: ``(position, stamp_i, stamp_j, rel_pose7, cov6, arrival)`` of each loop
    closure (``t_i`` already read from its ``header.frame_id``) that arrived before message
    ``position`` and at ``arrival`` on the caller's clock; ``stamps_ns``: the batch's stamps as
    the caller has them.  The same as the messages through
    :func:`paced_odometry_batch` in runs between the closures, each closure through
    :meth:`Session.loop_closure` with its due outputs taken at its arrival.  Not with
    per-message corrected poses (:func:`per_message_poses`).

    Returns
    -------
    outcomes, closure_outcomes
        One per odometry message, one per closure.
    publications : list of (int, Outputs)
        After which message (``-1 - c``: closure ``c``) outputs were taken, and what.
    """
    if per_message_poses(session):
        raise ValueError("per-message corrected poses: take the messages one at a time")
    outcomes, closed = session.backend.add_prepared_inputs(batch, [c[:5] for c in closures])
    return outcomes, closed, session.odometry_run_taken(
        stamps_ns, batch.poses7, outcomes, arrivals_ns,
        [(c[0], o, c[5]) for c, o in zip(closures, closed, strict=True)])
