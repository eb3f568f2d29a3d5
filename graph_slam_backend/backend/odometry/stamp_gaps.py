"""Odometry messages that never arrived, estimated from gaps in the stamps (ROS-free).

A front-end publishes odometry at a steady rate, so a stamp step much longer than the usual
one means messages were lost on the way (a subscription queue that overflowed, a network
drop) or the front-end stalled.  :class:`StampGapCounter` keeps a running estimate of the
usual step (the median of the first steps, then an exponential average over the steps
that are not gaps) and counts, for each
step longer than :data:`GAP_FACTOR` times it, one gap and ``round(step / usual) - 1``
messages estimated missing.  O(1) per message, no arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["GAP_FACTOR", "StampGapCounter"]

#: A stamp step longer than this many usual steps is a gap (one missing message doubles it).
GAP_FACTOR = 1.5
#: Weight of a new step in the running usual step.
_SMOOTHING = 0.05
#: Steps seen before gaps are counted (their median starts the usual step).
_WARM_UP = 9


@dataclass
class StampGapCounter:
    """Counts gaps in an increasing stream of stamps (integer nanoseconds).

    Attributes
    ----------
    gaps
        Stamp steps longer than :data:`GAP_FACTOR` usual steps.
    missing
        Messages estimated missing in those gaps.
    """

    gaps: int = 0
    missing: int = 0
    _last: int | None = None
    _usual: float = 0.0
    _steps: int = 0
    _first_steps: list[float] = field(default_factory=list)

    def add(self, stamp_ns: int, arrived_between: int = 0) -> int:
        """Take the next stamp; return the messages estimated missing before it (0 mostly).

        ``arrived_between``: messages that arrived since the last stamp but were refused
        (they fill the gap).  A stamp not newer than the last one is ignored.
        """
        last = self._last
        if last is None or stamp_ns <= last:
            if last is None:
                self._last = stamp_ns
            return 0
        self._last = stamp_ns
        step = float(stamp_ns - last)
        warm = self._steps >= _WARM_UP
        if arrived_between > 0:  # a step over refused messages: not a usual step
            missing = max(0, int(round(step / self._usual)) - 1 - arrived_between) if warm else 0
            self._count(missing)
            return missing
        self._steps += 1
        if not warm:  # the usual step: the median of the first ones
            self._first_steps.append(step)
            self._usual = sorted(self._first_steps)[len(self._first_steps) // 2]
            return 0
        if step > GAP_FACTOR * self._usual:
            missing = max(1, int(round(step / self._usual)) - 1)
            self._count(missing)
            return missing
        self._usual += _SMOOTHING * (step - self._usual)
        return 0

    def add_run(self, stamps_ns: Any, arrived_between: int = 0) -> None:
        """:meth:`add` on each of many stamps in turn (``arrived_between`` before the first).

        The same arithmetic on plain floats, without a call per stamp once warmed up.
        """
        stamps = stamps_ns.tolist() if isinstance(stamps_ns, np.ndarray) else list(stamps_ns)
        k = 0
        while k < len(stamps) and (self._last is None or self._steps < _WARM_UP or k == 0):
            self.add(int(stamps[k]), arrived_between if k == 0 else 0)
            k += 1
        last, usual, steps = self._last, self._usual, self._steps
        for stamp in stamps[k:]:
            if stamp <= last:
                continue
            step = float(stamp - last)
            last = stamp
            steps += 1
            if step > GAP_FACTOR * usual:
                self._count(max(1, int(round(step / usual)) - 1))
            else:
                usual += _SMOOTHING * (step - usual)
        self._last, self._usual, self._steps = last, usual, steps

    def _count(self, missing: int) -> None:
        if missing > 0:
            self.gaps += 1
            self.missing += missing

    def restart(self) -> None:
        """Forget the last stamp (a reset: the next stamp starts a new stream; counts kept)."""
        self._last = None
        self._usual = 0.0
        self._steps = 0
        self._first_steps = []
