"""Aliasing guard: a group of wrong closures that agree with each other is rejected as a group.

Perceptual aliasing (two corridors that look alike) makes a front-end send a whole run of
wrong loop closures: every closure of the run places the robot at the same wrong place, one
rigid transform off the truth, so they agree with each other and with the odometry along the
run.  The consistency gate (:mod:`graph_slam_backend.solver.consistency`) rejects the first
ones, while the map is still well localized; but with every closure of the run rejected the
trajectory follows the odometry alone, its drift grows, and after some tens of keyframes a
batch of the run fits within the drift: the robust kernel follows it, the gate passes it, and
the true closures after the run are then rejected instead.

The guard remembers the closures the gate rejected (keyframes and measurement, the last
``capacity`` of them) and, before each solve, checks every new closure ``k = (i, j, z)``
against the rejected ones ``m`` of the ``window`` keyframes before ``j``: where would ``j``
be if ``m``'s claim held, ``P_m = X_im * z_m * between(X_jm, X_j)``, against where ``k``
claims it, ``P_k = X_i * z``, both at the current estimate; their discrepancy is a
Mahalanobis distance under ``k``'s information.  ``k`` is *aliased* when the nearest rejected
claim is within ``max_error`` and nearer than every accepted closure's claim of that window:
it says what an already rejected closure said.  It is removed before the solve (reason
``aliased``) and remembered in turn, so the run is rejected closure by closure as it arrives,
however long it is.  The odometry between ``j_m`` and ``j`` is short, so two claims of one
run differ by the noise and a little drift, while a true closure and a wrong one differ by
the aliasing transform (1-3 m, 90 degrees).  Random wrong closures claim random places and
match nothing.  Only closures the gate has judged are evidence of a place: the claims of new
closures not judged yet (a wrong group's next ones among them) neither clear a candidate nor
support a held closure.  A run starts only from a clear rejection where the map was
localized (:func:`anchored_rejections`).

The matching is vectorised over new closures x remembered closures (both bounded).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from graph_slam_backend.geometry import group
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.solver.residuals import errors_se2, errors_se3, weighted_squares

#: A rejection starts a group only when its statistic exceeds this times ``max_error``
#: (:func:`anchored_rejections`).
GROUP_START_FACTOR = 2.0

__all__ = ["GROUP_START_FACTOR", "RejectedClaims", "aliased_closures",
           "anchored_rejections", "claim_distances", "supported_closures"]


@dataclass
class RejectedClaims:
    """The most recent rejected closures: keyframes ``(older, newer)`` and measurements."""

    pose_size: int
    capacity: int = 1000
    older: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    newer: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    measurements: np.ndarray | None = None

    def __post_init__(self) -> None:
        """Allocate the empty measurement array."""
        if self.measurements is None:
            self.measurements = np.zeros((0, self.pose_size))

    def add(self, graph: PoseGraph, edges: np.ndarray) -> None:
        """Remember the closures ``edges`` of ``graph`` (before they are removed)."""
        edges = np.asarray(edges, dtype=np.int64).reshape(-1)
        if not edges.size:
            return
        older, newer, z = _claims(graph, edges)
        keep = slice(-self.capacity, None)
        self.older = np.concatenate([self.older, older])[keep]
        self.newer = np.concatenate([self.newer, newer])[keep]
        self.measurements = np.concatenate([self.measurements, z])[keep]


    def forget(self, older: np.ndarray, newer: np.ndarray) -> None:
        """Drop the remembered claims of the closures ``(older, newer)``."""
        gone = np.isin(self.older * (1 << 32) + self.newer,
                       np.asarray(older, np.int64) * (1 << 32) + np.asarray(newer, np.int64))
        self.older, self.newer = self.older[~gone], self.newer[~gone]
        self.measurements = self.measurements[~gone]


def _oriented(dim: int, i: np.ndarray, j: np.ndarray, z: np.ndarray) -> tuple:
    """``(older, newer, measurements)`` of closures ``i -> j``, measurements older to newer."""
    flip = i > j
    if flip.any():
        z = z.copy()
        z[flip] = group(dim).inverse(z[flip])
    return np.minimum(i, j), np.maximum(i, j), z


def claim_distances(dim: int, poses: np.ndarray, new: tuple, old: tuple,
                    information: np.ndarray) -> np.ndarray:
    """Mahalanobis distances ``(K, M)`` between the new closures' claims and the old ones'.

    Parameters
    ----------
    dim
        2 or 3.
    poses
        The estimate ``(N, pose_size)``.
    new, old
        ``(older, newer, measurements)`` of the ``K`` new and ``M`` old closures (older to
        newer).
    information
        ``(K, d, d)`` information of the new closures.
    """
    lie = group(dim)
    ik, jk, zk = new
    im, jm, zm = old
    k, m = ik.size, im.size
    claim_k = np.repeat(lie.compose(poses[ik], zk), m, axis=0)
    carried = lie.between(poses[np.tile(jm, k)], poses[np.repeat(jk, m)])
    claim_m = lie.compose(lie.compose(poses[np.tile(im, k)], np.tile(zm, (k, 1))), carried)
    fn = errors_se2 if dim == 2 else errors_se3
    identity = np.broadcast_to(lie.identity(), claim_k.shape)
    with np.errstate(invalid="ignore", over="ignore"):
        s = weighted_squares(fn(claim_k, claim_m, identity), np.repeat(information, m, axis=0))
    d = np.sqrt(np.maximum(s, 0.0)).reshape(k, m)
    return np.where(np.isfinite(d), d, np.inf)


def _claims(graph: PoseGraph, edges: np.ndarray) -> tuple:
    """``(older, newer, measurements)`` of closure ``edges``, oriented older to newer."""
    return _oriented(graph.dim, graph.edge_i[edges], graph.edge_j[edges],
                     graph.measurements[edges])


def _nearest_claim(graph: PoseGraph, edges: np.ndarray | tuple, old: tuple, window: int,
                   ahead: int = 0, information: np.ndarray | None = None) -> np.ndarray:
    """Per new closure, the least claim distance to the ``old`` closures of its window.

    The new closures are graph ``edges``, or ``(older, newer, measurements)`` with their
    ``information``.  The window of a closure is the ``window`` keyframes up to its newer
    keyframe and the ``ahead`` keyframes after it; ``inf`` where no old closure lies in it.
    """
    if isinstance(edges, tuple):
        new = edges
    else:
        new, information = _claims(graph, edges), graph.information[edges]
    lo, hi = new[1].min() - window, new[1].max() + ahead
    inside = (old[1] >= lo) & (old[1] <= hi)
    old = tuple(a[inside] for a in old)
    if not old[0].size:
        return np.full(new[0].size, np.inf)
    d = claim_distances(graph.dim, graph.poses, new, old, information)
    lag = new[1][:, None] - old[1][None, :]
    return np.where((lag >= -ahead) & (lag <= window), d, np.inf).min(axis=1, initial=np.inf)


def _accepted_claims(graph: PoseGraph, excluded: np.ndarray) -> tuple:
    """Claims of the graph's loop closures other than ``excluded``."""
    loops = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    return _claims(graph, np.setdiff1d(loops, excluded))


def anchored_rejections(graph: PoseGraph, edges: np.ndarray, distances: np.ndarray,
                        window: int, max_error: float) -> np.ndarray:
    """Which rejected closures start a group: clearly refuted where the map was localized.

    ``distances``: the statistic each was rejected with (``nan``: unknown).  Only a closure
    that contradicts an accepted closure of its window starts a group (the map was localized
    there, and the rejected one claimed another place), and only one rejected by more than
    :data:`GROUP_START_FACTOR` times ``max_error``.  A closure rejected after a long stretch
    without closures (a correct one whose innovation the drift made large) has no accepted
    closure in its window and starts none.  One rejected near the threshold is at the edge
    of what the test can tell: a wrong group shifted by a metre scores 7-11 standard
    deviations in the innovation test as its first closures arrive, and so does a true
    closure after the map has followed such a group; a run agreeing with it is no evidence
    either way, and rejecting the run would turn one marginal verdict into hundreds (the
    group is then judged closure by closure by the gate).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1)
    if not edges.size or window <= 0:
        return np.zeros(edges.size, dtype=bool)
    clear = ~(np.asarray(distances, float).reshape(-1) <= GROUP_START_FACTOR * max_error)
    if not clear.any():
        return clear
    d = _nearest_claim(graph, edges, _accepted_claims(graph, edges), window)
    return clear & np.isfinite(d) & (d > max_error)


def aliased_closures(graph: PoseGraph, candidates: np.ndarray, rejected: RejectedClaims,
                     window: int, max_error: float,
                     unjudged: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return the candidate closures that repeat a rejected claim, and their distances.

    Parameters
    ----------
    graph
        The graph at the current estimate (its poses).
    candidates
        Edge indices of the new closures.
    rejected
        The remembered rejected closures that start or continue a group.
    window
        Keyframes before a candidate's newer keyframe in which claims are compared.
    max_error
        Largest Mahalanobis distance of a match.
    unjudged
        Edge indices of the graph's closures the gate has not judged yet (default: the
        candidates): their claims are no evidence of the place, only accepted closures' are.

    Returns
    -------
    tuple of numpy.ndarray
        ``(edges, distances)``: the aliased candidates (in increasing order) and their
        distance to the nearest rejected claim.
    """
    candidates = np.asarray(candidates, dtype=np.int64).reshape(-1)
    empty = np.zeros(0, np.int64), np.zeros(0)
    if not (candidates.size and rejected.older.size and window > 0 and max_error > 0):
        return empty
    old = (rejected.older, rejected.newer, rejected.measurements)
    d_rejected = _nearest_claim(graph, candidates, old, window)
    near = d_rejected <= max_error
    if not near.any():
        return empty
    d_accepted = np.full(candidates.size, np.inf)
    unjudged = candidates if unjudged is None else np.union1d(candidates, unjudged)
    d_accepted[near] = _nearest_claim(graph, candidates[near],
                                      _accepted_claims(graph, unjudged), window)
    hit = near & (d_rejected < d_accepted)
    return candidates[hit], d_rejected[hit]


class HeldRecord(Protocol):
    """The held closures :func:`supported_closures` reads: ``size`` of them.

    The optimization cycle's record of rejected closures: per closure its keyframes
    ``edge_i -> edge_j``, measurement and information.
    """

    size: int
    edge_i: np.ndarray
    edge_j: np.ndarray
    measurements: np.ndarray
    information: np.ndarray


def supported_closures(graph: PoseGraph, held: HeldRecord, window: int,
                       max_error: float, unjudged: np.ndarray) -> np.ndarray:
    """Which held closures an accepted closure now supports: re-decide them.

    A held closure is *supported* when an accepted closure of the ``window`` keyframes
    before or after its newer keyframe claims its place within ``max_error``: the map has
    since been localized there, and by a claim that agrees with it.  A true closure held
    because it agreed with a wrongly rejected one becomes supported as the true closures
    that follow it are accepted; a wrong group's closures claim another place than the
    accepted ones (1-3 m, 90 degrees) and stay held.  ``unjudged``: edge indices of the
    graph's closures the gate has not judged yet; they support nothing (a wrong group's
    next closures would vouch for its held ones).
    """
    if not (held.size and window > 0 and max_error > 0):
        return np.zeros(held.size, dtype=bool)
    inside = np.maximum(held.edge_i, held.edge_j) < graph.num_poses
    out = np.zeros(held.size, dtype=bool)
    if inside.any():
        new = _oriented(graph.dim, held.edge_i[inside], held.edge_j[inside],
                        held.measurements[inside])
        d = _nearest_claim(graph, new, _accepted_claims(graph, unjudged), window,
                           ahead=window, information=held.information[inside])
        out[inside] = d <= max_error
    return out
