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
    entry_mask : np.ndarray
        Which of the ``M * 4 * d * d`` block entries (blocks ii, ij, ji, jj) are kept.
    entry_position : np.ndarray
        For every kept entry, its position in the CSC data array.
    diagonal_position : np.ndarray
        Position of every diagonal entry of ``H`` in the CSC data array.
    gradient_mask, gradient_position : np.ndarray
        The same for the ``M * 2 * d`` entries of ``b`` (blocks i, j).

    """

    num_vars: int
    tangent_size: int
    slot: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    entry_mask: np.ndarray
    entry_position: np.ndarray
    diagonal_position: np.ndarray
    gradient_mask: np.ndarray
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
    num_vars = int(free.sum()) * d
    si, sj = slot[edge_i], slot[edge_j]
    # Block (row pose, col pose) for the blocks ii, ij, ji, jj of every edge: (M, 4).
    row_pose = np.stack([si, si, sj, sj], 1)
    col_pose = np.stack([si, sj, si, sj], 1)
    r = np.arange(d)
    rows = row_pose[:, :, None, None] * d + r[None, None, :, None]
    cols = col_pose[:, :, None, None] * d + r[None, None, None, :]
    rows, cols = np.broadcast_arrays(rows, cols)
    entry_mask = ((row_pose >= 0) & (col_pose >= 0))[:, :, None, None]
    entry_mask = np.broadcast_to(entry_mask, rows.shape).reshape(-1)
    keys = (cols.reshape(-1)[entry_mask].astype(np.int64) * max(num_vars, 1)
            + rows.reshape(-1)[entry_mask])
    # Every free pose's own diagonal block, so the pattern has a full diagonal.
    diag_pose = np.arange(num_vars // d) if d else np.arange(0)
    diag_rows = (diag_pose[:, None, None] * d + r[None, :, None]).repeat(d, 2)
    diag_cols = (diag_pose[:, None, None] * d + r[None, None, :]).repeat(d, 1)
    diag_keys = diag_cols.reshape(-1).astype(np.int64) * max(num_vars, 1) + diag_rows.reshape(-1)
    unique, inverse = np.unique(np.concatenate([keys, diag_keys]), return_inverse=True)
    entry_position = inverse[: keys.shape[0]]
    col_of = unique // max(num_vars, 1)
    indices = (unique % max(num_vars, 1)).astype(np.int32)
    indptr = np.zeros(num_vars + 1, np.int64)
    np.cumsum(np.bincount(col_of, minlength=num_vars), out=indptr[1:])
    diagonal = np.arange(num_vars, dtype=np.int64)
    diagonal_position = np.searchsorted(unique, diagonal * max(num_vars, 1) + diagonal)
    grad_pose = np.stack([si, sj], 1)
    gradient_mask = np.broadcast_to((grad_pose >= 0)[:, :, None], grad_pose.shape + (d,))
    gradient_mask = gradient_mask.reshape(-1)
    gradient_position = (grad_pose[:, :, None] * d + r).reshape(-1)[gradient_mask]
    return SparsityPattern(num_vars, d, slot, indptr, indices, entry_mask, entry_position,
                           diagonal_position, gradient_mask, gradient_position)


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
    h_data = np.bincount(pattern.entry_position, weights=h_blocks.reshape(-1)[pattern.entry_mask],
                         minlength=pattern.nnz)
    b = np.bincount(pattern.gradient_position, weights=g_blocks.reshape(-1)[pattern.gradient_mask],
                    minlength=pattern.num_vars)
    return h_data, b


def expand_step(pattern: SparsityPattern, dx: np.ndarray, num_poses: int) -> np.ndarray:
    """Return per-pose increments ``(N, d)`` from the reduced step; fixed poses get zero."""
    d = pattern.tangent_size
    out = np.zeros((num_poses, d))
    free = pattern.slot >= 0
    out[free] = dx.reshape(-1, d)
    return out
