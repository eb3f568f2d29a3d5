"""Rejected loop closures held to be re-decided, and given back to the gate.

Two kinds of rejection are not final.  A closure the aliasing guard held (``aliased``) is
re-decided once accepted closures support the place it claims
(:func:`~graph_slam_backend.solver.aliasing_guard.supported_closures`).  A closure the
gate rejected (``inconsistent``) under a covariance scale that has risen since
(:mod:`~graph_slam_backend.backend.optimization.covariance_scale`: the front-end's covariances
turned
out overconfident) is re-decided when its score is within the new threshold: the first
closures of a stream are judged before enough of them are in to measure the scale.

Given back, a closure rejoins the graph as a new one and is judged by the gate like any
other at that optimization (not by the guard again; that verdict is final), its claim
leaves the guard's memory, and the counters move it from ``closures_rejected_<reason>``
back to ``closures_accepted`` (``closures_readmitted``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graph_slam_backend.backend.counters import LOG, Counters
from graph_slam_backend.backend.odometry_history import format_stamp
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.validation.reasons import Reason

__all__ = ["HeldClosures", "give_back"]


@dataclass
class HeldClosures:
    """Rejected closures held to be re-decided (the last ``capacity``).

    Per closure, as the graph held it: keyframes ``edge_i -> edge_j``, measurement,
    information, the message's stamps ``(t_i, t_j)`` and the score it was rejected with
    (standard deviations of its stated covariance).
    """

    pose_size: int
    tangent_size: int
    capacity: int = 1000
    edge_i: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    edge_j: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    measurements: np.ndarray | None = None
    information: np.ndarray | None = None
    stamps: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))

    _FIELDS = ("edge_i", "edge_j", "measurements", "information", "stamps", "scores")

    def __post_init__(self) -> None:
        """Allocate the empty arrays."""
        if self.measurements is None:
            self.measurements = np.zeros((0, self.pose_size))
        if self.information is None:
            self.information = np.zeros((0, self.tangent_size, self.tangent_size))

    @property
    def size(self) -> int:
        """Closures held."""
        return int(self.edge_i.size)

    def add(self, graph: PoseGraph, edges: np.ndarray, stamps: np.ndarray,
            scores: np.ndarray) -> None:
        """Hold the closures ``edges`` of ``graph`` (before they are removed)."""
        edges = np.asarray(edges, dtype=np.int64).reshape(-1)
        new = (graph.edge_i[edges], graph.edge_j[edges], graph.measurements[edges],
               graph.information[edges], np.asarray(stamps, np.int64).reshape(-1, 2),
               np.asarray(scores, float).reshape(-1))
        for name, values in zip(self._FIELDS, new, strict=True):
            setattr(self, name, np.concatenate([getattr(self, name), values])[-self.capacity:])

    def take(self, mask: np.ndarray) -> tuple[np.ndarray, ...]:
        """Remove the held closures of ``mask``; return their arrays (in field order)."""
        out = tuple(getattr(self, name)[mask] for name in self._FIELDS)
        for name in self._FIELDS:
            setattr(self, name, getattr(self, name)[~mask])
        return out


def give_back(held: tuple[np.ndarray, ...], reason: Reason, why: str, store: Any,
              closures: Any, claims: Any, counters: Counters) -> np.ndarray:
    """Put closures taken from a :class:`HeldClosures` back as new closures; their edges.

    ``store``: the keyframe store (``add_loop_closure``); ``closures``: the closure book
    (``edge_stamps``, ``unverified``, ``rejected``); ``claims``: the guard's
    :class:`~graph_slam_backend.solver.aliasing_guard.RejectedClaims`; ``why`` ends the
    log line.
    """
    edge_i, edge_j, z, info, stamps, _ = held
    older, newer = np.minimum(edge_i, edge_j), np.maximum(edge_i, edge_j)
    claims.forget(older, newer)
    pairs = set(zip(older.tolist(), newer.tolist(), strict=True))
    kept = [r for r in closures.rejected
            if not (r[2] == reason and (min(r[:2]), max(r[:2])) in pairs)]
    closures.rejected.clear()
    closures.rejected.extend(kept)
    edges = []
    for k, l_, zk, ik, (ti, tj) in zip(edge_i.tolist(), edge_j.tolist(), z, info,
                                       stamps.tolist(), strict=True):
        edge = store.add_loop_closure(k, l_, zk, ik)
        edges.append(edge)
        closures.edge_stamps[edge] = (ti, tj)
        closures.unverified.add(edge)
        counters.count("closures_readmitted")
        counters.values["closures_accepted"] += 1
        counters.values[f"closures_rejected_{reason}"] -= 1
        LOG.info("loop closure re-admitted (was %s): %s -> %s (keyframes %d -> %d): %s",
                 reason, format_stamp(ti), format_stamp(tj), k, l_, why)
    return np.asarray(edges, np.int64)
