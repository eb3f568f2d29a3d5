"""The keyframes and the pose graph they form.

Keyframe ``k`` is pose (vertex) ``k`` of the
:class:`~graph_slam_backend.graph.pose_graph.PoseGraph`.  Besides the graph, the store
keeps per keyframe its stamp, its odometry pose (odom frame) and the odometry edge into it
(``-1``: none), and the versions that tell the other parts of the back-end what changed.

Pending keyframes
-----------------
Keyframes after the first are made on the per-message path, where a PoseGraph append per
keyframe costs more than everything else.  They wait in a pending batch (their odometry
measurement and information) and go into the graph in one vectorised :meth:`KeyframeStore.flush`.
The flush is explicit: every operation that needs the complete graph (optimization,
outputs, saving, :attr:`Backend.graph`) calls it; nothing else touches the graph while
keyframes are pending.  Keyframe ``m`` enters the graph at ``X_base * between(O_base, O_m)``,
``base`` being the last keyframe already in it: the latest estimate composed with the
odometry since.

Loop closures wait in the same batch, in arrival order among the odometry edges
(:meth:`KeyframeStore.add_loop_closure` returns the index the edge gets), so a closure costs
no graph append of its own.  A closure marks a *piece boundary*: at the flush the keyframes
before it are chained from ``base`` and the ones after it from the last of them (with its
quaternion normalized as the graph stores it), exactly the poses a flush at every closure
would give.

Trajectory segments and clock epochs
------------------------------------
A *segment* is a piece of trajectory with no trusted odometry link to the one before (see
:mod:`graph_slam_backend.backend.odometry.segments`).  Its first keyframe ``b`` is linked to
keyframe
``b - 1`` by a very weak ``SEGMENT_LINK`` edge instead of an odometry edge, and nothing is
ever chained through ``between(O_{b-1}, O_b)`` (the two odometry poses may belong to
different odometry frames): keyframe ``b`` starts at ``X_{b-1} * Z_link`` and the keyframes
after it are chained from it.  A *clock epoch* starts wherever a keyframe stamp is not after
the previous one (a clock reset); stamps increase within an epoch, and a stamp is looked up
in the newest epoch whose stamps span it (else the newest that began before it).  Both are
recovered from the graph's edge kinds and the stamps on :meth:`KeyframeStore.restore`:
nothing extra is saved.  The intake also says when a clock reset starts an epoch
(:meth:`KeyframeStore.begin_epoch`), and a loop closure's stamps are looked up in the epoch
:mod:`graph_slam_backend.backend.closures.clock_epochs` resolves them to.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from graph_slam_backend.backend.counters import Counters
from graph_slam_backend.backend.measurements import CovarianceRules
from graph_slam_backend.geometry import group, se3
from graph_slam_backend.graph.growable import GrowableArray
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph
from graph_slam_backend.params.config import BackendConfig

__all__ = ["KeyframeStore", "renumbered"]


def renumbered(edges: np.ndarray, removed: np.ndarray) -> np.ndarray:
    """Renumber the surviving ``edges`` once the sorted, unique ``removed`` edges are gone."""
    return edges - np.searchsorted(removed, edges)


class KeyframeStore:
    """Keyframe stamps, odometry poses and odometry edges, and the pose graph.

    Attributes
    ----------
    stamps, odometry, edge_into
        Per keyframe: stamp (int64 ns), odometry pose ``(3|7,)``, odometry edge into it.
    version
        Changes whenever keyframes or edges are added or removed.
    estimate_version
        Changes whenever the poses are replaced by an optimization.
    closure_version
        Changes whenever the set of loop closures changes.
    removal_version
        :attr:`version` at the last edge removal (older snapshots are stale).
    marginal_hint
        ``((estimate_version, closure_version), keyframe, covariance)`` from the
        incremental optimizer (the root of its Bayes tree), or ``None``; valid while the
        versions match.
    newest_stamp
        Stamp of the last keyframe as a plain int (``None``: no keyframe yet), for the
        per-message path.
    """

    def __init__(self, dim: int, rules: CovarianceRules, counters: Counters) -> None:
        self.dim = dim
        self.rules = rules
        self._counters = counters
        self._graph = PoseGraph(dim)
        self._edge_i: list[int] = []  # pending edges, in order: odometry, links, closures
        self._edge_j: list[int] = []
        self._measurements: list[np.ndarray] = []
        self._information: list[np.ndarray] = []
        self._kinds: list[int] = []
        self._chain_edges: list[int] = []  # positions of the pending keyframes' own edges
        self._pieces: list[int] = []  # store size at each pending closure (piece boundaries)
        # pending edge -> its covariance, made information at the flush (:meth:`_converted`)
        self._covariances: dict[int, np.ndarray] = {}
        self._links: dict[int, np.ndarray] = {}  # segment start -> its link's measurement
        self._epochs: list[int] = [0]  # first keyframe of each clock epoch
        self._epoch_pending = False
        self.stamps = GrowableArray((), np.int64, 64)
        self.odometry = GrowableArray((group(dim).POSE_SIZE,), float, 64)
        self.edge_into = GrowableArray((), np.int64, 64)
        self.version = 0
        self.estimate_version = 0
        self.closure_version = 0
        self.removal_version = 0
        self.marginal_hint: tuple[tuple[int, int], int, np.ndarray] | None = None
        self.newest_stamp: int | None = None

    # ----------------------------------------------------------------- keyframes
    @property
    def size(self) -> int:
        """Number of keyframes (pending ones included)."""
        return self.stamps.size

    @property
    def has_edges(self) -> bool:
        """Whether the graph has (or will have, once flushed) an edge."""
        return self._graph.num_edges > 0 or bool(self._kinds)

    @property
    def segment_starts(self) -> list[int]:
        """First keyframes of the segments after the first, increasing (a copy)."""
        return sorted(self._links)

    def add_first(self, stamp: int, pose: np.ndarray) -> int:
        """Add the first keyframe: the fixed origin of the graph, at its odometry pose."""
        index = self._graph.add_pose(pose, fixed=True)
        self.edge_into.append_one(-1)
        self._append(stamp, pose)
        return index

    def add_with_covariance(
        self, stamp: int, pose: np.ndarray, measurement: np.ndarray, covariance: np.ndarray
    ) -> int:
        """:meth:`add`, the information to come from ``covariance`` at the flush."""
        self._covariances[len(self._kinds)] = covariance
        return self._add_pending(stamp, pose, measurement, None, EdgeKind.ODOMETRY)

    def reconfigure(self, config: BackendConfig) -> None:
        """Take live parameter changes: the covariance rules (see :class:`CovarianceRules`)."""
        self.rules = CovarianceRules.from_config(config)

    def _converted(self) -> None:
        """Turn the covariances of the pending edges into information (:attr:`rules`)."""
        if self._covariances:
            positions = list(self._covariances)
            infos = self.rules.information([self._covariances[k] for k in positions],
                                           [self._kinds[k] for k in positions], self.dim,
                                           self._counters)
            for k, info in zip(positions, infos, strict=True):
                self._information[k] = info
            self._covariances.clear()

    def add_segment_start(
        self, stamp: int, pose: np.ndarray, link: np.ndarray, information: np.ndarray
    ) -> int:
        """Add a pending keyframe that starts a new segment (see the module docstring).

        ``link`` is the measurement of its weak ``SEGMENT_LINK`` edge from the previous
        keyframe (where the new keyframe starts relative to it), ``information`` that
        edge's information; ``pose`` is its odometry pose (possibly in a new odom frame).
        """
        index = self._add_pending(stamp, pose, link, information, EdgeKind.SEGMENT_LINK)
        self._links[index] = np.array(link, dtype=float)
        return index

    def _add_pending(
        self, stamp: int, pose: np.ndarray, measurement: np.ndarray,
        information: np.ndarray | None, kind: EdgeKind,
    ) -> int:
        index = self.stamps.size
        if self._epoch_pending or (self.newest_stamp is not None and stamp <= self.newest_stamp):
            self._epochs.append(index)
            self._epoch_pending = False
        self._chain_edges.append(len(self._kinds))
        self._pend_edge(index - 1, index, measurement, information, kind)
        self._append(stamp, pose)
        return index

    def _pend_edge(
        self, i: int, j: int, measurement: np.ndarray, information: np.ndarray | None, kind: int
    ) -> int:
        """Queue an edge for the next flush; return the edge index it will get."""
        self._edge_i.append(i)
        self._edge_j.append(j)
        self._measurements.append(measurement)
        self._information.append(information)
        self._kinds.append(int(kind))
        return self._graph.num_edges + len(self._kinds) - 1

    def _append(self, stamp: int, pose: np.ndarray) -> None:
        self.stamps.append_one(stamp)
        self.odometry.append_one(pose)
        self.newest_stamp = stamp
        self.version += 1

    def begin_epoch(self) -> None:
        """Start a new clock epoch at the next keyframe (the clock was reset).

        Also inferred when a keyframe's stamp is not after the previous one; this covers a
        reset to a stamp still after the last keyframe's (which :meth:`restore` cannot see).
        """
        self._epoch_pending = True

    @property
    def epoch_count(self) -> int:
        """Number of clock epochs with keyframes."""
        return len(self._epochs) if self.size else 0

    def epoch_spans(self) -> list[tuple[int, int]]:
        """``(first, last)`` keyframe stamp of each clock epoch, oldest first."""
        stamps = self.stamps.view()
        bounds = [*self._epochs, stamps.shape[0]]
        return [(int(stamps[a]), int(stamps[b - 1]))
                for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]

    def epoch_of(self, keyframe: int) -> int:
        """Clock epoch of a keyframe."""
        return int(np.searchsorted(self._epochs, keyframe, side="right")) - 1

    def move_last_odometry(self, pose: np.ndarray) -> None:
        """Give the last keyframe a new odometry pose (the odometry frame restarted)."""
        self.odometry.view()[-1] = pose

    def chained(self, anchor: np.ndarray, start: int, stop: int | None = None) -> np.ndarray:
        """Poses of keyframes ``start + 1 .. stop - 1`` hung off keyframe ``start`` at ``anchor``.

        ``anchor * between(O_start, O_m)``: the odometry since ``start`` on top of an estimate,
        restarted at each segment start ``b`` in between from ``X_{b-1} * Z_link`` (one
        vectorised composition per segment, never through ``between(O_{b-1}, O_b)``).
        """
        odom = self.odometry.view()
        stop = odom.shape[0] if stop is None else stop
        g = group(self.dim)
        pieces = []
        for b in [b for b in self.segment_starts if start < b < stop] + [stop]:
            pieces.append(g.compose(anchor, g.between(odom[start], odom[start + 1: b])))
            if b < stop:
                previous = pieces[-1][-1] if b - start > 1 else anchor
                anchor, start = g.compose(previous, self._links[b]), b
                pieces.append(anchor[None])
        return np.concatenate(pieces)

    # ----------------------------------------------------------------- the graph
    def _pending_poses(self, base: int) -> np.ndarray:
        """Return the pending keyframes' initial poses: chained from ``base``, piece by piece."""
        graph, stop = self._graph, self.size
        if not any(base < b < stop for b in self.segment_starts):
            return self._pending_in_one_segment(base)
        anchor, start, pieces = graph.poses[base], base, []
        for b in [*self._pieces, stop]:
            if b <= start + 1:
                continue  # no keyframe since the previous boundary
            piece = self.chained(anchor, start, b)
            if self.dim == 3:  # as the graph stores them, where the next piece starts
                piece[:, 3:] = se3.renormalize_quat(piece[:, 3:])
            pieces.append(piece)
            anchor, start = piece[-1], b - 1
        return np.concatenate(pieces)

    def _pending_in_one_segment(self, base: int) -> np.ndarray:
        """:meth:`_pending_poses` when no segment starts among them, all pieces at once.

        Piece ``p`` (keyframes after ``start_p`` up to its boundary) hangs off its anchor
        ``A_p``, the last pose of the piece before: ``A_p * between(O_start_p, O_m)``.  The
        anchors are chained one composition each; then one vectorised composition gives
        every pose, row for row the operations of the piece-by-piece loop.
        """
        odom, g = self.odometry.view(), group(self.dim)
        starts, start = [], base  # each non-empty piece's start keyframe, as the loop skips
        for b in [*self._pieces, self.size]:
            if b > start + 1:
                starts.append(start)
                start = b - 1
        starts = np.asarray(starts, np.int64)
        steps = g.between(odom[starts[:-1]], odom[starts[1:]])
        anchors = np.empty((starts.size, odom.shape[1]))
        anchors[0] = self._graph.poses[base]
        for p in range(1, starts.size):
            anchors[p] = g.compose(anchors[p - 1], steps[p - 1])
            if self.dim == 3:  # as the graph stores it, where the next piece starts
                anchors[p, 3:] = se3.renormalize_quat(anchors[p, 3:])
        keyframes = np.arange(base + 1, self.size)
        piece = np.searchsorted(starts, keyframes) - 1  # the last start before each
        poses = g.compose(anchors[piece], g.between(odom[starts[piece]], odom[keyframes]))
        if self.dim == 3:
            poses[:, 3:] = se3.renormalize_quat(poses[:, 3:])
        return poses

    def flush(self) -> PoseGraph:
        """Put the pending keyframes and edges into the graph; return it.

        One vectorised batch (see the module docstring).  Cheap when nothing is pending.
        """
        if not self._kinds:
            return self._graph
        graph = self._graph
        self._converted()
        if self.size > graph.num_poses:
            graph.add_poses(self._pending_poses(graph.num_poses - 1))
        edges = graph.add_edges(
            np.asarray(self._edge_i, dtype=np.int64),
            np.asarray(self._edge_j, dtype=np.int64),
            np.asarray(self._measurements),
            np.asarray(self._information),
            np.asarray(self._kinds, dtype=np.int8),
        )
        self.edge_into.append(edges[self._chain_edges])
        for pending in (self._edge_i, self._edge_j, self._measurements, self._information,
                        self._kinds, self._chain_edges, self._pieces):
            pending.clear()
        return graph

    def add_loop_closure(
        self, k: int, l_: int, z: np.ndarray, information: np.ndarray | None,
        covariance: np.ndarray | None = None,
    ) -> int:
        """Add a loop closure edge between keyframes ``k`` and ``l_``; return its index.

        It waits for the next :meth:`flush` with the pending keyframes (see the module
        docstring).  ``covariance``: a covariance whose information is to come at the flush
        (``information`` is then ``None``), as :meth:`add_with_covariance`.
        """
        if self.size > self._graph.num_poses:
            self._pieces.append(self.size)
        if covariance is not None:
            self._covariances[len(self._kinds)] = covariance
        edge = self._pend_edge(k, l_, z, information, EdgeKind.LOOP_CLOSURE)
        self.closure_version += 1
        self.version += 1
        return edge

    def remove_edges(self, edges: np.ndarray) -> None:
        """Remove the sorted, unique loop closure ``edges``; renumber the odometry edges."""
        self.flush().remove_edges(edges)
        edge_into = self.edge_into.view()
        valid = edge_into >= 0
        edge_into[valid] = renumbered(edge_into[valid], edges)
        self.closure_version += 1
        self.version += 1
        self.removal_version = self.version

    def set_estimate(self, poses: np.ndarray) -> int:
        """Set the first ``len(poses)`` keyframes, re-base the rest; return how many re-based.

        Keyframes after the optimized ones follow the new estimate through the odometry:
        ``X_m = X_new[n-1] * between(O_{n-1}, O_m)``.
        """
        graph = self.flush()
        n = poses.shape[0]
        new = graph.poses.copy()
        new[:n] = poses
        extra = graph.num_poses - n
        if extra > 0 and n > 0:
            new[n:] = self.chained(poses[n - 1], n - 1)
        graph.set_poses(new)
        self.estimate_version += 1
        return max(extra, 0) if n > 0 else 0

    # ----------------------------------------------------------------- save / resume
    def state(self) -> dict[str, Any]:
        """Return what a save keeps of the store beside the g2o file (JSON-ready).

        The keyframe stamps and odometry poses, and what g2o cannot say: the edge kinds
        and the fixed gauge.  :meth:`restore` takes it back.
        """
        graph = self.flush()
        return {
            "keyframe_stamps": self.stamps.view().tolist(),
            "keyframe_odometry": self.odometry.view().tolist(),
            "edge_kinds": graph.edge_kind.astype(int).tolist(),
            "fixed": np.flatnonzero(graph.fixed).tolist(),
        }

    def restore(self, graph: PoseGraph, state: dict[str, Any]) -> None:
        """Take a saved graph (as read from its g2o file) and :meth:`state` back.

        Raises
        ------
        ValueError
            The saved edge kinds do not match the graph.
        """
        kinds = np.asarray(state["edge_kinds"], dtype=np.int8)
        if kinds.shape != (graph.num_edges,):
            raise ValueError("resume data: edge kinds do not match the graph")
        fixed = np.zeros(graph.num_poses, dtype=bool)
        fixed[np.asarray(state["fixed"], dtype=np.int64)] = True
        rebuilt = PoseGraph(graph.dim)  # the g2o file says neither the kinds nor the gauge
        rebuilt.add_poses(graph.poses, fixed=fixed)
        rebuilt.add_edges(graph.edge_i, graph.edge_j, graph.measurements, graph.information,
                          kinds, check_definite=False)
        self._take(rebuilt, np.asarray(state["keyframe_stamps"], dtype=np.int64),
                   np.asarray(state["keyframe_odometry"], dtype=float))

    def _take(self, graph: PoseGraph, stamps: np.ndarray, odometry: np.ndarray) -> None:
        """Take a saved graph (with edge kinds and gauge) and its keyframe rows."""
        self._graph = graph
        for pending in (self._edge_i, self._edge_j, self._measurements, self._information,
                        self._kinds, self._chain_edges, self._pieces, self._covariances):
            pending.clear()
        self.stamps.replace(stamps)
        self.odometry.replace(odometry)
        edge_into = np.full(stamps.shape[0], -1, dtype=np.int64)
        chain = np.isin(graph.edge_kind, (EdgeKind.ODOMETRY, EdgeKind.SEGMENT_LINK))
        odometry_edges = np.flatnonzero(chain & (graph.edge_j == graph.edge_i + 1))
        edge_into[graph.edge_j[odometry_edges]] = odometry_edges
        self.edge_into.replace(edge_into)
        links = np.flatnonzero(graph.edge_kind == EdgeKind.SEGMENT_LINK)
        self._links = {
            int(graph.edge_j[e]): graph.measurements[e].copy() for e in links.tolist()
        }
        self._epochs = [0, *(np.flatnonzero(np.diff(stamps) <= 0) + 1).tolist()]
        self._epoch_pending = False
        self.newest_stamp = int(stamps[-1]) if stamps.size else None
        self.version = 1

    # ----------------------------------------------------------------- stamps
    def _epoch(self, stamp: int, epoch: int | None = None) -> tuple[int, int]:
        """Keyframe range ``[first, stop)`` of the clock epoch to look ``stamp`` up in.

        ``epoch`` if given (clamped to the last one); else the newest epoch whose stamps
        span it; else the newest one begun before it; else the first.  One step per clock
        reset, not per keyframe.
        """
        stamps = self.stamps.view()
        bounds = [*self._epochs, stamps.shape[0]]
        ranges = list(zip(bounds[:-1], bounds[1:], strict=True))
        if epoch is not None:
            return ranges[min(max(int(epoch), 0), len(ranges) - 1)]
        ranges.reverse()
        for first, stop in ranges:
            if stamps[first] <= stamp <= stamps[stop - 1]:
                return first, stop
        for first, stop in ranges:
            if stamps[first] <= stamp:
                return first, stop
        return ranges[-1]

    def nearest(self, stamp: int, epoch: int | None = None, horizon: int | None = None) -> int:
        """Index of the keyframe whose stamp is nearest (ties: the older one).

        ``horizon`` (ns): a keyframe after the stamp counts only up to ``stamp + horizon``
        (0: the keyframe at or before the stamp; the first one for a stamp before every
        keyframe).  Within the clock epoch ``epoch`` (default: the one :meth:`_epoch` finds
        for ``stamp``); an epoch with no keyframe yet (the odometry restarted at a resume
        before its clock was reset) is the last keyframe's, whose odometry pose was moved
        into it.  A stamp before a segment's first keyframe goes to the keyframe before it
        (the older segment), never across the segment start.
        """
        if epoch is not None and epoch >= len(self._epochs):
            return self.size - 1
        first, stop = self._epoch(stamp, epoch)
        stamps = self.stamps.view()[first:stop]
        k = int(np.searchsorted(stamps, stamp))
        if k == 0:
            return first
        late = k < stamps.shape[0] and horizon is not None and stamps[k] - stamp > horizon
        if k == stamps.shape[0] or late:
            return first + k - 1
        if first + k in self._links:
            return first + k - 1
        return first + (k - 1 if stamp - stamps[k - 1] <= stamps[k] - stamp else k)

    def newest_stamp_in(self, epoch: int) -> int | None:
        """Stamp of the newest keyframe of clock epoch ``epoch`` (``None``: it has none)."""
        if not self.size or epoch >= len(self._epochs):
            return None
        return int(self.stamps.view()[self._epoch(0, epoch)[1] - 1])

    def is_keyframe_stamp(self, stamp: int, epoch: int | None = None) -> bool:
        """Whether a keyframe has exactly this stamp (in its clock epoch, or ``epoch``)."""
        if epoch is not None and epoch >= len(self._epochs):
            return False
        first, stop = self._epoch(stamp, epoch)
        stamps = self.stamps.view()[first:stop]
        k = int(np.searchsorted(stamps, stamp))
        return k < stamps.shape[0] and int(stamps[k]) == stamp

    def exact_odometry(self, stamp: int, keyframe: int) -> np.ndarray | None:
        """Odometry pose of ``keyframe`` (a copy) if ``stamp`` is its stamp, else None."""
        if int(self.stamps.view()[keyframe]) == stamp:
            return self.odometry.view()[keyframe].copy()
        return None
