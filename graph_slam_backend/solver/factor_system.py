"""The normal equations over variables of several kinds, with mixed block sizes.

The variables are nodes: the poses (``d`` = 3 or 6 each) first, then the points (2 or 3
each). A node held fixed (the gauge pose, a point that cannot be determined) has no rows or
columns. The reduced system numbers the free nodes' scalars in node order; the fill-reducing
order is computed on the nodes (AMD on the node graph, as the pose-only system does) and
expanded to their scalars, each node's in a row.

As for pose graphs (:mod:`graph_slam_backend.solver.linear_system`) the structure is
computed once per graph structure: one ``unique`` over the scalar keys of every factor's
blocks gives ``H``'s CSC pattern and, for every block entry, its position in the CSC data.
The pose-pose edges' positions are laid out as the pose-only pattern lays them out
(``M x 4`` blocks ii, ij, ji, jj, row-major), so the same compiled fill sums them into the
mixed ``H``; every other factor kind adds ``J_a^T W J_b`` per slot pair ``(a, b)`` with one
``bincount``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_slam_backend.solver.linear_system import SparsityPattern
from graph_slam_backend.solver.ordering import pose_ordering


@dataclass(frozen=True)
class VariableLayout:
    """Where every node's scalars sit in the reduced system.

    Attributes
    ----------
    num_poses, pose_size, num_points, point_size : int
        Node counts and block sizes.
    start : np.ndarray
        Per node (poses, then points), its first scalar in the reduced system; -1 if fixed.
    size : np.ndarray
        Per node, its block size.
    num_vars : int
        Size of the reduced system.

    """

    num_poses: int
    pose_size: int
    num_points: int
    point_size: int
    start: np.ndarray
    size: np.ndarray
    num_vars: int

    def pose_node(self, index: np.ndarray) -> np.ndarray:
        """Node of poses (their index)."""
        return np.asarray(index, np.int64)

    def point_node(self, index: np.ndarray) -> np.ndarray:
        """Node of points: after every pose."""
        return np.asarray(index, np.int64) + self.num_poses

    def increments(self, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split a reduced step into pose ``(N, d)`` and point ``(L, p)`` increments."""
        return (self._part(dx, 0, self.num_poses, self.pose_size),
                self._part(dx, self.num_poses, self.num_points, self.point_size))

    def _part(self, dx: np.ndarray, first: int, count: int, size: int) -> np.ndarray:
        out = np.zeros((count, size))
        start = self.start[first:first + count]
        free = start >= 0
        out[free] = dx[start[free][:, None] + np.arange(size)]
        return out


def variable_layout(num_poses: int, pose_size: int, num_points: int, point_size: int,
                    fixed_poses: np.ndarray, fixed_points: np.ndarray) -> VariableLayout:
    """Return the layout of the free poses' and points' scalars, in node order."""
    size = np.concatenate([np.full(num_poses, pose_size), np.full(num_points, point_size)])
    free = ~np.concatenate([np.asarray(fixed_poses, bool), np.asarray(fixed_points, bool)])
    widths = np.where(free, size, 0)
    start = np.concatenate([[0], np.cumsum(widths)[:-1]]).astype(np.int64)
    start[~free] = -1
    return VariableLayout(num_poses, pose_size, num_points, point_size, start,
                          size.astype(np.int64), int(widths.sum()))


@dataclass(frozen=True)
class FactorSlots:
    """The variables one factor kind touches: a node array ``(K,)`` per slot."""

    nodes: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class KindPositions:
    """Where one factor kind's blocks go, its slots' variables side by side (``s`` wide).

    ``hessian``: ``(K, s, s)`` positions of ``J^T W J`` in the CSC data (``nnz`` if
    dropped); ``gradient``: ``(K, s)`` positions of ``J^T W e`` in ``b`` (``num_vars`` if
    dropped), ``J = [J_slot0, J_slot1, ...]``.
    """

    hessian: np.ndarray
    gradient: np.ndarray


def _node_pairs(edge_i: np.ndarray, edge_j: np.ndarray, kinds: list[FactorSlots]
                ) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[list[tuple[int, int]]]]:
    """Return the (row node, column node) arrays of every block, and each kind's pairs.

    The pose-pose edges' four blocks (ii, ij, ji, jj) come first, then each kind's slot pairs.
    """
    ends = (np.asarray(edge_i, np.int64), np.asarray(edge_j, np.int64))
    blocks = [(ends[a], ends[b]) for a, b in _EDGE_PAIRS]
    kind_pairs = []
    for kind in kinds:
        pairs = [(a, b) for a in range(len(kind.nodes)) for b in range(len(kind.nodes))]
        kind_pairs.append(pairs)
        blocks += [(kind.nodes[a], kind.nodes[b]) for a, b in pairs]
    return blocks, kind_pairs


_EDGE_PAIRS = ((0, 0), (0, 1), (1, 0), (1, 1))


def factor_pattern(layout: VariableLayout, edge_i: np.ndarray, edge_j: np.ndarray,
                   kinds: list[FactorSlots]
                   ) -> tuple[SparsityPattern, list[KindPositions], np.ndarray]:
    """Return the pattern of ``H``, every other kind's positions, the scalar ordering.

    The pattern holds the pose-pose edges' positions; the ordering is a fill-reducing
    permutation of the scalars.

    The work is done on node blocks (one ``unique`` over their keys); each block is then
    expanded arithmetically: in CSC order, scalar column ``c`` of node ``v`` holds the
    scalars of every row node of block column ``v``, row nodes ascending.
    """
    n = layout.num_vars
    free = layout.start >= 0
    num_nodes = free.shape[0]
    blocks, kind_pairs = _node_pairs(edge_i, edge_j, kinds)
    keys = [np.where(free[r] & free[c], c * num_nodes + r, -1) for r, c in blocks]
    diag = np.flatnonzero(free).astype(np.int64) * (num_nodes + 1)
    flat = np.concatenate(keys + [diag])
    unique, inverse = np.unique(flat, return_inverse=True)
    dropped = unique.shape[0] > 0 and unique[0] < 0
    unique = unique[1:] if dropped else unique
    inverse = inverse - int(dropped)  # -1 for dropped blocks
    bcol, brow = unique // num_nodes, unique % num_nodes
    rsize, csize = layout.size[brow], layout.size[bcol]
    col_rows = np.bincount(bcol, weights=rsize, minlength=num_nodes).astype(np.int64)
    first = np.searchsorted(bcol, bcol)  # first block of each block's column
    row_offset = np.cumsum(rsize) - rsize - (np.cumsum(rsize) - rsize)[first]
    col_count = np.repeat(col_rows[free], layout.size[free])
    indptr = np.concatenate([[0], np.cumsum(col_count)]).astype(np.int64)
    nnz = int(indptr[-1])
    width = int(layout.size.max()) if num_nodes else 0
    r = np.arange(width)
    # table[u, r, c]: position of entry (r, c) of block u (nnz beyond the block's size)
    col_scalar = layout.start[bcol][:, None] + r  # (U, width)
    safe_col = np.minimum(col_scalar, max(n - 1, 0))
    table = (indptr[safe_col][:, None, :] + row_offset[:, None, None] + r[None, :, None])
    inside = (r[None, :, None] < rsize[:, None, None]) & (r[None, None, :] < csize[:, None, None])
    table = np.where(inside, table, nnz)
    indices = np.empty(nnz, np.int32)
    row_scalar = np.broadcast_to((layout.start[brow][:, None] + r)[:, :, None], table.shape)
    indices[table[inside]] = row_scalar[inside]
    padded = np.concatenate([table, np.full((1, width, width), nnz, table.dtype)])
    positions, used = [], 0
    for (rows, cols), k in zip(blocks, keys, strict=True):
        where = inverse[used:used + k.shape[0]]
        used += k.shape[0]
        da = int(layout.size[rows[0]]) if rows.size else 0
        db = int(layout.size[cols[0]]) if cols.size else 0
        positions.append(padded[where][:, :da, :db])
    diag_block = inverse[used:]
    diagonal_position = table[np.repeat(diag_block, layout.size[free]),
                              _within(layout.size[free]), _within(layout.size[free])]
    return (_edge_pattern(layout, edge_i, edge_j, indptr, indices, positions,
                          diagonal_position),
            _kind_positions(layout, kinds, kind_pairs, positions[4:]),
            _scalar_order(layout, edge_i, edge_j, kinds))


def _within(sizes: np.ndarray) -> np.ndarray:
    """Return ``0..size-1`` for every size, concatenated."""
    return np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)


def _scalars(layout: VariableLayout, nodes: np.ndarray) -> np.ndarray:
    """Return ``(K, size)`` positions in ``b`` of nodes of one size (``num_vars`` if fixed)."""
    size = int(layout.size[nodes[0]]) if nodes.size else 0
    start = layout.start[nodes]
    return np.where(start[:, None] >= 0, start[:, None] + np.arange(size), layout.num_vars)


def _edge_pattern(layout: VariableLayout, edge_i: np.ndarray, edge_j: np.ndarray,
                  indptr: np.ndarray, indices: np.ndarray, positions: list,
                  diagonal_position: np.ndarray) -> SparsityPattern:
    """Return the pattern with the pose-pose edges' positions.

    Laid out as the pose-only pattern lays them out: ``M x 4`` blocks ii, ij, ji, jj,
    row-major, in ``H``; ``M x 2`` blocks in ``b``.
    """
    ends = (np.asarray(edge_i, np.int64), np.asarray(edge_j, np.int64))
    edge_entries = np.stack(positions[:4], 1).reshape(-1)
    edge_gradient = np.stack([_scalars(layout, e) for e in ends], 1).reshape(-1)
    poses = layout.start[:layout.num_poses]
    pose_slot = np.where(poses >= 0, poses // max(layout.pose_size, 1), -1)
    return SparsityPattern(layout.num_vars, layout.pose_size, pose_slot, indptr, indices,
                           edge_entries, diagonal_position, edge_gradient)


def _kind_positions(layout: VariableLayout, kinds: list[FactorSlots],
                    kind_pairs: list, positions: list) -> list[KindPositions]:
    out, at = [], 0
    for kind, pairs in zip(kinds, kind_pairs, strict=True):
        sizes = [int(layout.size[nodes[0]]) if nodes.size else 0 for nodes in kind.nodes]
        first = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        count = kind.nodes[0].shape[0]
        hessian = np.empty((count, first[-1], first[-1]), np.int64)
        for idx, (a, b) in enumerate(pairs):
            hessian[:, first[a]:first[a + 1], first[b]:first[b + 1]] = positions[at + idx]
        at += len(pairs)
        gradient = np.concatenate([_scalars(layout, nodes) for nodes in kind.nodes], 1)
        out.append(KindPositions(hessian, gradient))
    return out


def _scalar_order(layout: VariableLayout, edge_i: np.ndarray, edge_j: np.ndarray,
                  kinds: list[FactorSlots]) -> np.ndarray:
    """Return AMD's order of the free nodes, expanded to their scalars."""
    free = layout.start >= 0
    free_index = np.cumsum(free) - 1
    pairs_a, pairs_b = [np.asarray(edge_i, np.int64)], [np.asarray(edge_j, np.int64)]
    for kind in kinds:
        for a in kind.nodes:
            for b in kind.nodes:
                pairs_a.append(a)
                pairs_b.append(b)
    a, b = np.concatenate(pairs_a), np.concatenate(pairs_b)
    keep = free[a] & free[b]
    order = pose_ordering(int(free.sum()), free_index[a[keep]], free_index[b[keep]])
    free_nodes = np.flatnonzero(free)[order]
    starts, sizes = layout.start[free_nodes], layout.size[free_nodes]
    offsets = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    return np.repeat(starts, sizes) + offsets


def kind_blocks(jacobians: tuple[np.ndarray, ...], omega: np.ndarray, errors: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Return one kind's ``J^T W J`` ``(K, s, s)`` and ``J^T W e`` ``(K, s)``.

    ``J`` is its slots' Jacobians side by side (the layout of :class:`KindPositions`).
    """
    j = jacobians[0] if len(jacobians) == 1 else np.concatenate(jacobians, 2)
    jt_w = np.swapaxes(j, 1, 2) @ omega
    return jt_w @ j, (jt_w @ errors[:, :, None])[..., 0]
