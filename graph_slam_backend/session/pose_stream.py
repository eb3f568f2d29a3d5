"""One corrected pose per odometry message, decimated to a rate, queued for the publisher.

A live consumer of ``corrected_pose`` (a controller, a logger) wants one pose per odometry
message, at that message's stamp; coalescing it with the path and markers (as the other
outputs are) dropped about half of them at 40 Hz and skipped the stamps that arrived while an
optimization was being applied.  :class:`CorrectedPoseStream` takes the pose computed at
each accepted message (decimated on the message stamps to ``corrected_pose_max_rate``, so
a replay of the same bag gives the same poses) and holds it until the publisher takes it;
the queue is bounded (:data:`QUEUE_SIZE`; the oldest poses go first, counted).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

from graph_slam_backend.backend import CorrectedPose

__all__ = ["QUEUE_SIZE", "CorrectedPoseStream"]

#: Poses held for the publisher at most (5 s at 200 Hz: a long optimization on the
#: publishing thread; older ones are dropped and counted).
QUEUE_SIZE = 1000
#: A message counts as one period after the previous pose when it is this fraction of a
#: period after it (stamps jitter around the nominal rate).
_PERIOD_SLACK = 0.9


class CorrectedPoseStream:
    """Queue of corrected poses, one per accepted odometry message at most ``max_rate`` Hz.

    Parameters
    ----------
    max_rate
        Hz on the message stamps (``corrected_pose_max_rate``; ``inf``: every message).
    queue_size
        Poses held at most.
    """

    def __init__(self, max_rate: float, queue_size: int = QUEUE_SIZE) -> None:
        self._queue: deque[CorrectedPose] = deque()
        self._size = int(queue_size)
        self._last: int | None = None
        self.dropped = 0
        self.set_rate(max_rate)

    def set_rate(self, max_rate: float) -> None:
        """Decimate to at most ``max_rate`` Hz from now on (``corrected_pose_max_rate``)."""
        rate = float(max_rate)
        self._min_step = 0 if math.isinf(rate) else int(_PERIOD_SLACK * 1e9 / rate)

    def offer(self, stamp_ns: int, corrected: Callable[[], CorrectedPose | None]) -> bool:
        """Queue ``corrected()`` for the message at ``stamp_ns`` unless decimated (return if so)."""
        last = self._last
        if last is not None and 0 <= stamp_ns - last < self._min_step:
            return False
        pose = corrected()
        if pose is None:
            return False
        self._last = stamp_ns
        if len(self._queue) >= self._size:
            self._queue.popleft()
            self.dropped += 1
        self._queue.append(pose)
        return True

    def __len__(self) -> int:
        return len(self._queue)

    def take(self) -> tuple[CorrectedPose, ...]:
        """Take every queued pose, oldest first."""
        if not self._queue:
            return ()
        poses = tuple(self._queue)
        self._queue.clear()
        return poses

    def restart(self) -> None:
        """Forget the queued poses and the decimation (a reset)."""
        self._queue.clear()
        self._last = None
