"""The normal equations ``H dx = -b`` of a pose graph, with a sparsity pattern built once.

As in g2o, the structure (which blocks of ``H`` are non-zero, where every edge's four blocks
land in the sparse storage) is computed once per graph structure; each iteration only refills
the values with one ``bincount`` over all block entries. ``H`` is stored as a full symmetric
CSC matrix (rows sorted within each column) over the free poses only: the rows and columns of
poses held fixed are suppressed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class SparsityPattern:
    """Where the edge blocks of ``H`` and ``b`` go, for one graph structure.

    Attributes
    ----------
    num_vars : int
        Size of the reduced system (free poses times the tangent size).
    tangent_size : int
        Degrees of freedom per pose.
    slot : np.ndarray
        Per pose, its position among the free poses, or -1 when held fixed.
    indptr, indices : np.ndarray
        CSC structure of ``H``.
    entry_position : np.ndarray
        For each of the ``M * 4 * d * d`` block entries (blocks ii, ij, ji, jj, row-major),
        its position in the CSC data array, or ``nnz`` when it touches a fixed pose.
    diagonal_position : np.ndarray
        Position of every diagonal entry of ``H`` in the CSC data array.
    gradient_position : np.ndarray
        For each of the ``M * 2 * d`` entries of ``b`` (blocks i, j), its position in ``b``,
        or ``num_vars`` for a fixed pose.

    """

    num_vars: int
    tangent_size: int
    slot: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    entry_position: np.ndarray
    diagonal_position: np.ndarray
    gradient_position: np.ndarray

    @property
    def nnz(self) -> int:
        """Number of stored entries of ``H``."""
        return int(self.indices.shape[0])

    def to_csc(self, data: np.ndarray) -> sp.csc_matrix:
        """Wrap values in this pattern as a scipy CSC matrix (no copy of the structure)."""
        return sp.csc_matrix((data, self.indices, self.indptr),
                             shape=(self.num_vars, self.num_vars))


def build_pattern(edge_i: np.ndarray, edge_j: np.ndarray, fixed: np.ndarray,
                  tangent_size: int) -> SparsityPattern:
    """Compute the sparsity pattern of ``H`` for edges between poses, some held fixed.

    The work is done on pose blocks (one ``unique`` over ``4 M`` block keys), then every
    block is expanded into its ``d x d`` entries with arithmetic only: in CSC order a block
    column with ``k`` distinct block rows holds, for each of its ``d`` scalar columns, ``k * d``
    entries, block rows ascending.

    Parameters
    ----------
    edge_i, edge_j : np.ndarray
        Pose indices of every edge, shape ``(M,)``.
    fixed : np.ndarray
        Which poses are held fixed, shape ``(N,)``.
    tangent_size : int
        Degrees of freedom per pose ``d``.

    Returns
    -------
    SparsityPattern
        The structure, ready to be filled by :func:`fill`.

    """
    d = tangent_size
    free = ~np.asarray(fixed, bool)
    slot = np.cumsum(free) - 1
    slot[~free] = -1
    num_free = int(free.sum())
    num_vars = num_free * d
    si, sj = slot[np.asarray(edge_i)], slot[np.asarray(edge_j)]
    # Block (row pose, col pose) of the blocks ii, ij, ji, jj of every edge: (M, 4).
    row_pose = np.stack([si, si, sj, sj], 1).reshape(-1)
    col_pose = np.stack([si, sj, si, sj], 1).reshape(-1)
    kept = (row_pose >= 0) & (col_pose >= 0)
    width = max(num_free, 1)
    keys = col_pose[kept].astype(np.int64) * width + row_pose[kept]
    diag = np.arange(num_free, dtype=np.int64) * (width + 1)  # every free pose's own block
    blocks, inverse = np.unique(np.concatenate([keys, diag]), return_inverse=True)
    block_col, block_row = blocks // width, blocks % width
    per_col = np.bincount(block_col, minlength=num_free)  # k per block column
    first_block = np.concatenate([[0], np.cumsum(per_col)[:-1]])
    rank = np.arange(blocks.shape[0]) - first_block[block_col]
    # Entry (block u, row r, col c) lands at start[u] + c * k * d + rank * d + r.
    start = first_block[block_col] * d * d
    r = np.arange(d)
    pos = (start[:, None, None] + r[None, None, :] * (per_col[block_col] * d)[:, None, None]
           + (rank * d)[:, None, None] + r[None, :, None])  # (U, row, col)
    col_count = np.repeat(per_col * d, d)
    indptr = np.concatenate([[0], np.cumsum(col_count)]).astype(np.int64)
    nnz = int(indptr[-1])
    indices = np.empty(nnz, np.int32)
    indices[pos.reshape(-1)] = (block_row[:, None, None] * d + r[None, :, None]
                                + 0 * r[None, None, :]).reshape(-1)
    sentinel = nnz  # dropped entries (a fixed pose's block) land in one extra bin
    entry_block = np.full(row_pose.shape[0], -1, np.int64)
    entry_block[kept] = inverse[: keys.shape[0]]
    entry_position = np.where(entry_block[:, None, None] >= 0,
                              pos[np.maximum(entry_block, 0)], sentinel)
    diag_vars = np.arange(num_vars)
    diag_block = inverse[keys.shape[0]:]
    diagonal_position = pos[np.repeat(diag_block, d), np.tile(r, num_free), np.tile(r, num_free)]
    grad_pose = np.stack([si, sj], 1)
    gradient_position = np.where(grad_pose[:, :, None] >= 0, grad_pose[:, :, None] * d + r,
                                 num_vars).reshape(-1)
    del diag_vars
    return SparsityPattern(num_vars, d, slot, indptr, indices, entry_position.reshape(-1),
                           diagonal_position, gradient_position)


def edge_blocks(a: np.ndarray, b: np.ndarray, information: np.ndarray, errors: np.ndarray,
                weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return the per-edge blocks of ``H`` ``(M, 4, d, d)`` and of ``b`` ``(M, 2, d)``.

    ``H_ii = A^T W A``, ``H_ij = A^T W B``, ``H_ji = H_ij^T``, ``H_jj = B^T W B``,
    ``b_i = A^T W e``, ``b_j = B^T W e`` with ``W = w * Omega`` (``w`` optional per-edge
    weights, as used by robust kernels).
    """
    omega = information if weights is None else information * weights[:, None, None]
    at_w = np.swapaxes(a, 1, 2) @ omega
    bt_w = np.swapaxes(b, 1, 2) @ omega
    h_ij = at_w @ b
    h = np.stack([at_w @ a, h_ij, np.swapaxes(h_ij, 1, 2), bt_w @ b], 1)
    g = np.stack([(at_w @ errors[:, :, None])[..., 0], (bt_w @ errors[:, :, None])[..., 0]], 1)
    return h, g


def fill(pattern: SparsityPattern, h_blocks: np.ndarray, g_blocks: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray]:
    """Sum edge blocks into the CSC data of ``H`` and the dense ``b``.

    Returns
    -------
    tuple of np.ndarray
        ``(h_data, b)``: values in ``pattern``'s CSC order, and the gradient vector.

    """
    h_data = np.bincount(pattern.entry_position, weights=h_blocks.reshape(-1),
                         minlength=pattern.nnz + 1)[: pattern.nnz]
    b = np.bincount(pattern.gradient_position, weights=g_blocks.reshape(-1),
                    minlength=pattern.num_vars + 1)[: pattern.num_vars]
    return h_data, b


def expand_step(pattern: SparsityPattern, dx: np.ndarray, num_poses: int) -> np.ndarray:
    """Return per-pose increments ``(N, d)`` from the reduced step; fixed poses get zero."""
    d = pattern.tangent_size
    out = np.zeros((num_poses, d))
    free = pattern.slot >= 0
    out[free] = dx.reshape(-1, d)
    return out
