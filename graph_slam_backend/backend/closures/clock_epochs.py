"""Which clock epoch a loop closure's stamps were read in.

A clock reset (see :mod:`graph_slam_backend.backend.odometry.segments`) starts a new *clock epoch*:
stamps increase within an epoch, but the same stamp can name a place in two epochs.  A loop
closure carries two bare stamps, ``t_i`` (older) and ``t_j`` (newer); this module decides
the epoch of each, from the *span* of every epoch: the first and last stamp it is known to
hold (its keyframes and its kept odometry; the current epoch's span ends at the newest
odometry).

Rule
----
``t_j`` belongs to

1. the current epoch if ``first_cur <= t_j <= last_cur + horizon`` (``horizon``:
   ``closure_future_seconds``; beyond ``last_cur`` it waits in the queue, as always);
2. else the newest older epoch whose span holds it (a closure the front-end sent late,
   after the reset, between places stamped in an older clock);
3. else, if ``t_j`` is after ``last_cur + horizon``, the current epoch (it is then
   rejected ``future_stamp``); otherwise no epoch (``unknown_stamp``).

``t_i`` belongs to the newest epoch ``e <= e_j`` whose span holds it, where the span of
``e_j`` itself is cut at ``t_j`` (``first <= t_i < t_j``): a closure from the new clock back
to a place stamped in an older one has ``t_i > t_j`` and is valid; the order check compares
``(epoch, stamp)`` pairs.  No such epoch: ``stamp_order`` if ``t_i >= t_j``, else
``unknown_stamp``.

While the intake holds a backward stamp jump (a clock reset waiting for confirmation) the
held stamps form a *provisional* newest epoch, so a closure stamped in the new clock waits
in the queue until the reset is confirmed (or is resolved again once it is contradicted).

Ambiguity
---------
Where two epochs overlap in time (the clock was reset to a stamp inside an older epoch's
span), a stamp in the overlap names a place in either; the rule takes the newest epoch that
is valid for the closure.  A closure really meant for the older epoch is then re-anchored in
the wrong place and left to the consistency gate.  A reset to a clock well before every
earlier stamp (to about zero, the usual case: a restarted computer or simulator) has no
overlap and no ambiguity.
"""

from __future__ import annotations

from collections.abc import Sequence

from graph_slam_backend.backend.odometry_history import format_stamp
from graph_slam_backend.validation.reasons import Reason

__all__ = ["Span", "epoch_spans", "resolve_closure", "resolve_newer", "resolve_older"]

#: ``(first, last)`` stamp of an epoch; ``None`` for an epoch with no known stamp.
Span = tuple[int, int] | None


def epoch_spans(
    keyframe_spans: Sequence[tuple[int, int]],
    history_spans: dict[int, tuple[int, int]],
    held: tuple[int, int] | None = None,
) -> list[Span]:
    """Compute every epoch's span: the union of its keyframes' and its kept odometry's.

    Parameters
    ----------
    keyframe_spans
        ``(first, last)`` keyframe stamp of epochs ``0, 1, ...``.
    history_spans
        ``{epoch: (first, last)}`` of the odometry history.
    held
        First and last stamp of a held clock reset: a provisional epoch after the others.
    """
    count = max(len(keyframe_spans), max(history_spans, default=-1) + 1)
    spans: list[Span] = []
    for e in range(count):
        pieces = [keyframe_spans[e]] if e < len(keyframe_spans) else []
        if e in history_spans:
            pieces.append(history_spans[e])
        spans.append((min(p[0] for p in pieces), max(p[1] for p in pieces)) if pieces else None)
    if held is not None:
        spans.append(held)
    return spans


def resolve_newer(stamp_j: int, spans: Sequence[Span], horizon_ns: int | None) -> int | None:
    """Resolve the epoch of a closure's newer stamp (see the module docstring; ``None``: none)."""
    if not spans:
        return None
    current = len(spans) - 1
    span = spans[current]
    ahead = span is not None and horizon_ns is not None and stamp_j > span[1] + horizon_ns
    if span is not None and span[0] <= stamp_j and not ahead:
        return current
    for e in range(current - 1, -1, -1):
        older = spans[e]
        if older is not None and older[0] <= stamp_j <= older[1]:
            return e
    return current if ahead and span[0] <= stamp_j else None


def resolve_older(
    stamp_i: int, stamp_j: int, epoch_j: int, spans: Sequence[Span]
) -> int | None:
    """Resolve the epoch of a closure's older stamp, at most ``epoch_j`` (``None``: none)."""
    for e in range(min(epoch_j, len(spans) - 1), -1, -1):
        span = spans[e]
        if span is None or stamp_i < span[0]:
            continue
        if stamp_i < stamp_j if e == epoch_j else stamp_i <= span[1]:
            return e
    return None


def _swapped(stamp_i: int, stamp_j: int, more: str) -> str:
    """Return the stamp-order rejection's text: the convention, the stamps look swapped."""
    return (f"stamp_i {format_stamp(stamp_i)} (header.frame_id) must be older than stamp_j "
            f"{format_stamp(stamp_j)} (header.stamp){more}: frame_id holds the older stamp "
            "t_i, header.stamp the newer t_j (README, 'Inputs and their meaning')")


def resolve_closure(
    stamp_i: int, stamp_j: int, spans: Sequence[Span], horizon_ns: int | None
) -> tuple[int | None, int | None] | tuple[str, str]:
    """Resolve the epochs ``(e_i, e_j)`` of a closure's stamps, or reject: ``(reason, text)``.

    ``(None, None)`` when no epoch has a stamp yet (no odometry: the closure waits).
    """
    if not any(span is not None for span in spans):
        if stamp_i >= stamp_j:
            return Reason.STAMP_ORDER, _swapped(stamp_i, stamp_j, "")
        return None, None
    epoch_j = resolve_newer(stamp_j, spans, horizon_ns)
    epoch_i = None if epoch_j is None else resolve_older(stamp_i, stamp_j, epoch_j, spans)
    if epoch_i is not None:
        return epoch_i, epoch_j
    if stamp_i >= stamp_j:
        return Reason.STAMP_ORDER, _swapped(stamp_i, stamp_j,
                                            " (and no earlier clock epoch holds it)")
    which, stamp = ("stamp_j", stamp_j) if epoch_j is None else ("stamp_i", stamp_i)
    first = min(span[0] for span in spans if span is not None)
    return Reason.UNKNOWN_STAMP, (
        f"{which} {format_stamp(stamp)} is before the first odometry of every clock epoch "
        f"that could hold it (first odometry {format_stamp(first)})"
    )
