"""Closure direction: rejected loop closures that would fit if the detector's pose were inverted.

The convention (README, 'Loop closures: direction') is that a closure's pose is the robot at
the newer stamp ``t_j`` (``header.stamp``) in the robot's frame at the older stamp ``t_i``
(``header.frame_id``).  Some detectors give the inverse, the older pose in the newer frame;
sent as they come, such closures are wrong by twice their own displacement and the gate
rejects most of them, silently as far as the user can tell.

When a closure is inserted (:meth:`~.closures.ClosureBook.insert`) its message ``m`` is
re-expressed between keyframes as ``Z_kl = A m B``; the *inverted hypothesis*
``Z'_kl = A m^-1 B`` is kept beside it until the gate has judged it.  For every closure the
gate rejects as ``inconsistent``, :class:`DirectionCheck` computes the Mahalanobis distance of
``Z'_kl`` at the estimate the gate reached without it, under the closure's information
(the covariance of ``m^-1`` differs from that of ``m`` by a rotation of its frame; the check
keeps the received one, a heuristic's approximation).  A rejected closure within
``max_error`` inverted is counted ``closures_inverted_suspected``; the first one is
warned about, naming the convention and the one-line fix.  The test is the plain distance at
the estimate, not the innovation test: after a long loop without an accepted closure the
drift can hide an inversion, which is then found at the next closure the map is localized
for (a stream whose closures are all inverted is found at its first short loops).
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.backend.counters import Counters, WarnOnce
from graph_slam_backend.backend.odometry_history import format_stamp
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.consistency import edge_distances

__all__ = ["COUNTER", "DirectionCheck"]

COUNTER = "closures_inverted_suspected"


class DirectionCheck:
    """Count (and warn once about) rejected closures that would fit inverted."""

    def __init__(self, counters: Counters) -> None:
        self._counters = counters
        self._warn_once = WarnOnce()

    def check(self, graph: PoseGraph, poses: np.ndarray, edges: np.ndarray,
              inverted: dict[int, np.ndarray], stamps: dict[int, tuple[int, int]],
              max_error: float) -> int:
        """Test the rejected closure ``edges`` of ``graph`` at ``poses``; return the suspects.

        ``inverted``: the inverted hypotheses by edge (edges without one are skipped);
        ``stamps``: the closures' ``(t_i, t_j)`` for the warning.
        """
        edges = np.asarray([e for e in np.asarray(edges, np.int64).tolist() if e in inverted],
                           dtype=np.int64)
        if not (edges.size and 0.0 < max_error < np.inf):
            return 0
        d = edge_distances(graph, poses, edges, np.stack([inverted[e] for e in edges.tolist()]))
        fits = d <= max_error
        found = int(fits.sum())
        if not found:
            return 0
        self._counters.count(COUNTER, found)
        edge = int(edges[fits][0])
        ti, tj = stamps.get(edge, (-1, -1))
        self._warn_once(
            COUNTER,
            "loop closure %s -> %s was rejected, but its pose inverted fits the map "
            "(%.3g standard deviations): the closure pose must be the robot at "
            "header.stamp (newer) in the robot's frame at the frame_id stamp (older); "
            "some detectors give the inverse: send inverse(T) (README, 'Loop closures: "
            "direction'). Counted as %s; warned once.",
            format_stamp(ti), format_stamp(tj), float(d[fits][0]), COUNTER,
        )
        return found
