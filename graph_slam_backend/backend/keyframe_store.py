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
The flush is explicit: every operation that needs the complete graph (closure insertion,
optimization, outputs, saving, :attr:`Backend.graph`) calls it; nothing else touches the
graph while keyframes are pending.  Keyframe ``m`` enters the graph at
``X_base * between(O_base, O_m)``, ``base`` being the last keyframe already in it: the
latest estimate composed with the odometry since.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.geometry import group
from graph_slam_backend.graph.growable import GrowableArray
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph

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
    newest_stamp
        Stamp of the last keyframe as a plain int (``None``: no keyframe yet), for the
        per-message path.
    """

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self._graph = PoseGraph(dim)
        self._measurements: list[np.ndarray] = []  # pending keyframes' odometry edges
        self._information: list[np.ndarray] = []
        self.stamps = GrowableArray((), np.int64, 64)
        self.odometry = GrowableArray((group(dim).POSE_SIZE,), float, 64)
        self.edge_into = GrowableArray((), np.int64, 64)
        self.version = 0
        self.estimate_version = 0
        self.closure_version = 0
        self.removal_version = 0
        self.newest_stamp: int | None = None

    # ----------------------------------------------------------------- keyframes
    @property
    def size(self) -> int:
        """Number of keyframes (pending ones included)."""
        return self.stamps.size

    @property
    def has_edges(self) -> bool:
        """Whether the graph has (or will have, once flushed) an edge."""
        return self._graph.num_edges > 0 or bool(self._measurements)

    def add_first(self, stamp: int, pose: np.ndarray) -> int:
        """Add the first keyframe: the fixed origin of the graph, at its odometry pose."""
        index = self._graph.add_pose(pose, fixed=True)
        self.edge_into.append_one(-1)
        self._append(stamp, pose)
        return index

    def add(
        self, stamp: int, pose: np.ndarray, measurement: np.ndarray, information: np.ndarray
    ) -> int:
        """Add a pending keyframe linked to the previous one by an odometry edge."""
        index = self.stamps.size
        self._measurements.append(measurement)
        self._information.append(information)
        self._append(stamp, pose)
        return index

    def _append(self, stamp: int, pose: np.ndarray) -> None:
        self.stamps.append_one(stamp)
        self.odometry.append_one(pose)
        self.newest_stamp = stamp
        self.version += 1

    def move_last_odometry(self, pose: np.ndarray) -> None:
        """Give the last keyframe a new odometry pose (the odometry frame restarted)."""
        self.odometry.view()[-1] = pose

    def chained(self, anchor: np.ndarray, start: int, stop: int | None = None) -> np.ndarray:
        """Poses of keyframes ``start + 1 .. stop - 1`` hung off keyframe ``start`` at ``anchor``.

        ``anchor * between(O_start, O_m)``: the odometry since ``start`` on top of an estimate.
        """
        odom = self.odometry.view()
        g = group(self.dim)
        return g.compose(anchor, g.between(odom[start], odom[start + 1: stop]))

    # ----------------------------------------------------------------- the graph
    def flush(self) -> PoseGraph:
        """Put the pending keyframes and their odometry edges into the graph; return it.

        One vectorised batch (see the module docstring).  Cheap when nothing is pending.
        """
        if not self._measurements:
            return self._graph
        graph = self._graph
        base = graph.num_poses - 1
        count = len(self._measurements)
        indices = graph.add_poses(self.chained(graph.poses[base], base, base + count + 1))
        edges = graph.add_edges(
            np.concatenate([[base], indices[:-1]]),
            indices,
            np.asarray(self._measurements),
            np.asarray(self._information),
            EdgeKind.ODOMETRY,
        )
        self.edge_into.append(edges)
        self._measurements.clear()
        self._information.clear()
        return graph

    def add_loop_closure(self, k: int, l_: int, z: np.ndarray, information: np.ndarray) -> int:
        """Add a loop closure edge between keyframes ``k`` and ``l_``; return its index."""
        edge = self.flush().add_edge(k, l_, z, information, EdgeKind.LOOP_CLOSURE)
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

    def restore(self, graph: PoseGraph, stamps: np.ndarray, odometry: np.ndarray) -> None:
        """Take a saved graph (with edge kinds and gauge) and its keyframe rows."""
        self._graph = graph
        self._measurements.clear()
        self._information.clear()
        self.stamps.replace(stamps)
        self.odometry.replace(odometry)
        edge_into = np.full(stamps.shape[0], -1, dtype=np.int64)
        odometry_edges = np.flatnonzero(
            (graph.edge_kind == EdgeKind.ODOMETRY) & (graph.edge_j == graph.edge_i + 1)
        )
        edge_into[graph.edge_j[odometry_edges]] = odometry_edges
        self.edge_into.replace(edge_into)
        self.newest_stamp = int(stamps[-1]) if stamps.size else None
        self.version = 1

    # ----------------------------------------------------------------- stamps
    def nearest(self, stamp: int) -> int:
        """Index of the keyframe whose stamp is nearest (ties: the older one)."""
        stamps = self.stamps.view()
        k = int(np.searchsorted(stamps, stamp))
        if k == 0:
            return 0
        if k == stamps.shape[0]:
            return k - 1
        return k - 1 if stamp - stamps[k - 1] <= stamps[k] - stamp else k

    def is_keyframe_stamp(self, stamp: int) -> bool:
        """Whether a keyframe has exactly this stamp."""
        stamps = self.stamps.view()
        k = int(np.searchsorted(stamps, stamp))
        return k < stamps.shape[0] and int(stamps[k]) == stamp

    def exact_odometry(self, stamp: int, keyframe: int) -> np.ndarray | None:
        """Odometry pose of ``keyframe`` (a copy) if ``stamp`` is its stamp, else None."""
        if int(self.stamps.view()[keyframe]) == stamp:
            return self.odometry.view()[keyframe].copy()
        return None
