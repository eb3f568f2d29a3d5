"""The pose graph as arrays: poses, edges, and which poses are held fixed.

The store grows by appending with amortized constant cost (capacity doubling); every
accessor returns a view of the filled part. Nothing here loops over edges or poses.
"""

from __future__ import annotations

import enum

import numpy as np

from graph_slam_backend.geometry import se3
from graph_slam_backend.geometry.conventions import POSE_SIZE, TANGENT_SIZE
from graph_slam_backend.graph.growable import GrowableArray


class EdgeKind(enum.IntEnum):
    """What an edge came from."""

    ODOMETRY = 0
    LOOP_CLOSURE = 1
    #: The very weak link from the last trusted keyframe to the first keyframe of a new
    #: trajectory segment (odometry fault or clock reset): never gated, robust kernels as
    #: for odometry (see :mod:`graph_slam_backend.backend.odometry.segments`).
    SEGMENT_LINK = 2


class GraphError(ValueError):
    """Raised for an operation the graph cannot take (unknown pose, bad shape, NaN)."""


class PoseGraph:
    """A pose graph in 2D (``dim=2``) or 3D (``dim=3``).

    Poses are stored in internal indices ``0..N-1`` in insertion order; ``vertex_ids`` keeps
    the external ids (g2o vertex ids). Edges refer to internal indices.

    Parameters
    ----------
    dim : int
        2 for SE(2), 3 for SE(3).

    """

    def __init__(self, dim: int) -> None:
        if dim not in POSE_SIZE:
            raise GraphError(f"dim must be 2 or 3, got {dim!r}")
        self.dim = dim
        self.pose_size = POSE_SIZE[dim]
        self.tangent_size = TANGENT_SIZE[dim]
        d = self.tangent_size
        self._poses = GrowableArray((self.pose_size,), float)
        self._fixed = GrowableArray((), bool)
        self._ids = GrowableArray((), np.int64)
        self._edge_ij = GrowableArray((2,), np.int64)
        self._meas = GrowableArray((self.pose_size,), float)
        self._info = GrowableArray((d, d), float)
        self._kind = GrowableArray((), np.int8)
        self._id_to_index: dict[int, int] | None = {}  # None: built from the ids when used
        self.structure_version = 0
        #: Counts the changes that rewrite edge rows (removals): while it stands, the first
        #: ``num_edges`` rows seen at any time are still the first rows now.
        self.edge_rewrites = 0

    # ----------------------------------------------------------------- accessors
    @property
    def num_poses(self) -> int:
        """Number of poses."""
        return self._poses.size

    @property
    def num_edges(self) -> int:
        """Number of edges."""
        return self._meas.size

    @property
    def poses(self) -> np.ndarray:
        """Current estimate, shape ``(N, pose_size)`` (a view)."""
        return self._poses.view()

    @property
    def fixed(self) -> np.ndarray:
        """Which poses are held fixed, shape ``(N,)`` bool (a view)."""
        return self._fixed.view()

    @property
    def vertex_ids(self) -> np.ndarray:
        """External ids of the poses, shape ``(N,)``."""
        return self._ids.view()

    @property
    def edge_i(self) -> np.ndarray:
        """First pose index of every edge, shape ``(M,)``."""
        return self._edge_ij.view()[:, 0]

    @property
    def edge_j(self) -> np.ndarray:
        """Second pose index of every edge, shape ``(M,)``."""
        return self._edge_ij.view()[:, 1]

    @property
    def measurements(self) -> np.ndarray:
        """Edge measurements ``Z_ij``, shape ``(M, pose_size)``."""
        return self._meas.view()

    @property
    def information(self) -> np.ndarray:
        """Edge information matrices, shape ``(M, d, d)``."""
        return self._info.view()

    @property
    def edge_kind(self) -> np.ndarray:
        """Edge kinds (:class:`EdgeKind` values), shape ``(M,)``."""
        return self._kind.view()

    def index_of(self, vertex_id: int) -> int:
        """Return the internal index of an external vertex id."""
        try:
            return self._index_map()[int(vertex_id)]
        except KeyError:
            raise GraphError(f"unknown vertex id {vertex_id}") from None

    def has_vertex(self, vertex_id: int) -> bool:
        """Return whether a vertex with this external id exists."""
        return int(vertex_id) in self._index_map()

    def _index_map(self) -> dict[int, int]:
        """Return the external id -> internal index map (built once for a frozen copy)."""
        if self._id_to_index is None:
            self._id_to_index = dict(zip(self.vertex_ids.tolist(), range(self.num_poses),
                                         strict=True))
        return self._id_to_index

    # ----------------------------------------------------------------- growth
    def add_poses(self, poses: np.ndarray, vertex_ids: np.ndarray | None = None,
                  fixed: np.ndarray | bool = False) -> np.ndarray:
        """Append poses; return their internal indices.

        Parameters
        ----------
        poses : np.ndarray
            Shape ``(K, pose_size)``. 3D quaternions are normalized.
        vertex_ids : np.ndarray, optional
            External ids; default: the internal indices.
        fixed : np.ndarray or bool
            Which of them are held fixed.

        Returns
        -------
        np.ndarray
            Internal indices, shape ``(K,)``.

        """
        poses = np.array(poses, float, ndmin=2)
        if poses.shape[1:] != (self.pose_size,):
            raise GraphError(f"poses must have shape (K, {self.pose_size}), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise GraphError("poses contain NaN or inf")
        if self.dim == 3:
            norms = np.linalg.norm(poses[:, 3:], axis=1)
            if np.any(norms < 1e-9):
                raise GraphError("a pose has a zero quaternion")
            poses[:, 3:] = se3.renormalize_quat(poses[:, 3:])
        start = self.num_poses
        indices = np.arange(start, start + poses.shape[0])
        ids = indices if vertex_ids is None else np.asarray(vertex_ids, np.int64).reshape(-1)
        if ids.shape[0] != poses.shape[0]:
            raise GraphError("vertex_ids and poses differ in length")
        new = dict(zip(ids.tolist(), indices.tolist(), strict=True))
        known = self._index_map()
        if len(new) != ids.shape[0] or any(k in known for k in new):
            raise GraphError("duplicate vertex id")
        known.update(new)
        self._poses.append(poses)
        self._ids.append(ids)
        self._fixed.append(np.broadcast_to(np.asarray(fixed, bool), (poses.shape[0],)))
        self.structure_version += 1
        return indices

    def add_pose(self, pose: np.ndarray, vertex_id: int | None = None,
                 fixed: bool = False) -> int:
        """Append one pose; return its internal index."""
        ids = None if vertex_id is None else [vertex_id]
        return int(self.add_poses(np.asarray(pose, float)[None], ids, fixed)[0])

    def add_edges(self, i: np.ndarray, j: np.ndarray, measurements: np.ndarray,
                  information: np.ndarray, kind: np.ndarray | int = EdgeKind.ODOMETRY,
                  check_definite: bool = True) -> np.ndarray:
        """Append edges between internal pose indices; return their edge indices.

        ``check_definite=False`` accepts information matrices that are symmetric but not
        positive definite (published g2o files have them; the file reader counts them).

        Raises
        ------
        GraphError
            On unknown poses, bad shapes, non-finite values, or an information matrix that is
            not symmetric positive definite. Nothing is appended then.

        """
        i = np.asarray(i, np.int64).reshape(-1)
        j = np.asarray(j, np.int64).reshape(-1)
        meas = np.array(measurements, float, ndmin=2)
        d = self.tangent_size
        info = np.array(information, float).reshape(-1, d, d)
        m = i.shape[0]
        if j.shape[0] != m or meas.shape != (m, self.pose_size) or info.shape[0] != m:
            raise GraphError("edge arrays differ in length or shape")
        if m and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= self.num_poses):
            raise GraphError("edge refers to an unknown pose")
        if not (np.all(np.isfinite(meas)) and np.all(np.isfinite(info))):
            raise GraphError("edge measurement or information contains NaN or inf")
        if not np.allclose(info, np.swapaxes(info, 1, 2), rtol=1e-9, atol=0.0):
            raise GraphError("edge information is not symmetric")
        if check_definite:
            try:
                np.linalg.cholesky(info)
            except np.linalg.LinAlgError:
                raise GraphError("edge information is not positive definite") from None
        if self.dim == 3:
            norms = np.linalg.norm(meas[:, 3:], axis=1)
            if np.any(norms < 1e-9):
                raise GraphError("an edge measurement has a zero quaternion")
            meas[:, 3:] = se3.renormalize_quat(meas[:, 3:])
        start = self.num_edges
        self._edge_ij.append(np.stack([i, j], 1))
        self._meas.append(meas)
        self._info.append(info)
        self._kind.append(np.broadcast_to(np.asarray(kind, np.int8), (m,)))
        self.structure_version += 1
        return np.arange(start, start + m)

    def add_edge(self, i: int, j: int, measurement: np.ndarray, information: np.ndarray,
                 kind: int = EdgeKind.ODOMETRY) -> int:
        """Append one edge; return its edge index."""
        return int(self.add_edges([i], [j], np.asarray(measurement)[None],
                                  np.asarray(information)[None], kind)[0])

    def remove_edges(self, indices: np.ndarray) -> None:
        """Remove edges by edge index (later edges shift down)."""
        mask = np.ones(self.num_edges, bool)
        mask[np.asarray(indices, np.int64)] = False
        for store in (self._edge_ij, self._meas, self._info, self._kind):
            store.keep(mask)
        self.structure_version += 1
        self.edge_rewrites += 1

    # ----------------------------------------------------------------- values
    def set_poses(self, poses: np.ndarray) -> None:
        """Replace the estimate of all poses (same shape as :attr:`poses`)."""
        poses = np.asarray(poses, float)
        if poses.shape != self.poses.shape:
            raise GraphError(f"expected poses of shape {self.poses.shape}, got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise GraphError("poses contain NaN or inf")
        self._poses.view()[:] = poses

    def set_fixed(self, indices: np.ndarray, value: bool = True) -> None:
        """Hold poses fixed (or release them), by internal index."""
        self._fixed.view()[np.asarray(indices, np.int64)] = value
        self.structure_version += 1

    def copy(self) -> PoseGraph:
        """Return an independent copy."""
        out = PoseGraph.__new__(PoseGraph)
        out.__dict__.update(self.__dict__)
        for name in ("_poses", "_fixed", "_ids", "_edge_ij", "_meas", "_info", "_kind"):
            setattr(out, name, getattr(self, name).copy())
        out._id_to_index = dict(self._index_map())
        return out

    def frozen_copy(self) -> PoseGraph:
        """Return a copy for a reader while this graph grows: no edge row copied.

        The poses and the fixed flags are copied (the estimate is set in place); the
        vertex ids and every edge array are shared read-only
        (:meth:`GrowableArray.frozen`: appends and removals here leave the shared rows as
        they were); the id map is built only when the copy is asked for an id.  The copy
        can grow or lose edges like any graph (its first change copies what it changes).
        """
        out = PoseGraph.__new__(PoseGraph)
        out.__dict__.update(self.__dict__)
        out._poses = self._poses.frozen(share=False)
        out._fixed = self._fixed.frozen(share=False)
        for name in ("_ids", "_edge_ij", "_meas", "_info", "_kind"):
            setattr(out, name, getattr(self, name).frozen())
        out._id_to_index = None
        return out
