"""The normal equations ``H dx = -b`` of a pose graph, with a sparsity pattern built once.

As in g2o, the structure (which blocks of ``H`` are non-zero, where every edge's four blocks
land in the sparse storage) is computed once per graph structure; each iteration only refills
the values with one ``bincount`` over all block entries. ``H`` is stored as a full symmetric
CSC matrix (rows sorted within each column) over the free poses only: the rows and columns of
poses held fixed are suppressed.

The block products and fills run the compiled loops of
``fill_loops.pxi`` (:mod:`~graph_slam_backend.solver.loops`) when
:mod:`~graph_slam_backend.solver.kernel_dispatch` says they are in use (same results to
rounding; the fill adds the same terms in the same order). :func:`hessian_values` and
:func:`gradient_values` are the fused forms the optimizer's iterations use: with the
compiled kernels no ``(M, 4, d, d)`` block array is made at all.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from graph_slam_backend.solver.kernel_dispatch import compiled, kernel_floats, kernel_indices

if TYPE_CHECKING:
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
        import scipy.sparse as sp  # here: slow to import, unused with CHOLMOD

        return sp.csc_matrix((data, self.indices, self.indptr),
                             shape=(self.num_vars, self.num_vars))


@dataclass(frozen=True)
class BlockStructure:
    """Which pose blocks of ``H`` are non-zero, independent of the tangent size.

    Computed once per graph structure and shared by every system over it (Gauss-Newton's
    ``d``-dimensional one and the chordal initialization's rotation and translation stages).

    Attributes
    ----------
    num_free : int
        Free poses.
    slot : np.ndarray
        Per pose, its position among the free poses, or -1 when held fixed.
    block_row, block_col : np.ndarray
        Free-pose indices of every non-zero block, column-major (sorted by column, then row);
        both triangles and the diagonal.
    per_col : np.ndarray
        Blocks per block column.
    edge_block : np.ndarray
        For each of the ``4 M`` edge blocks (ii, ij, ji, jj), its block index, or -1 when it
        touches a fixed pose.
    diagonal_block : np.ndarray
        Block index of every free pose's own block.
    edge_slots : np.ndarray
        ``(M, 2)`` free-pose index of the two ends of every edge (-1 when fixed).

    """

    num_free: int
    slot: np.ndarray
    block_row: np.ndarray
    block_col: np.ndarray
    per_col: np.ndarray
    edge_block: np.ndarray
    diagonal_block: np.ndarray
    edge_slots: np.ndarray


def block_structure(edge_i: np.ndarray, edge_j: np.ndarray, fixed: np.ndarray
                    ) -> BlockStructure:
    """Return the block structure of ``H`` for edges between poses, some held fixed.

    One ``unique`` over the ``4 M`` block keys (and the diagonal).
    """
    free = ~np.asarray(fixed, bool)
    slot = np.cumsum(free) - 1
    slot[~free] = -1
    num_free = int(free.sum())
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
    edge_block = np.full(row_pose.shape[0], -1, np.int64)
    edge_block[kept] = inverse[: keys.shape[0]]
    return BlockStructure(num_free, slot, block_row, block_col,
                          np.bincount(block_col, minlength=num_free), edge_block,
                          inverse[keys.shape[0]:], np.stack([si, sj], 1))


def expand_pattern(blocks: BlockStructure, tangent_size: int) -> SparsityPattern:
    """Expand a block structure into the scalar sparsity pattern for ``d x d`` blocks.

    Arithmetic only: in CSC order a block column with ``k`` distinct block rows holds, for
    each of its ``d`` scalar columns, ``k * d`` entries, block rows ascending.
    """
    kernels = compiled()
    if kernels is not None:
        return SparsityPattern(blocks.num_free * tangent_size, tangent_size, blocks.slot,
                               *_compiled_expansion(kernels, blocks, tangent_size))
    d = tangent_size
    num_free, per_col, block_col = blocks.num_free, blocks.per_col, blocks.block_col
    num_vars = num_free * d
    first_block = np.concatenate([[0], np.cumsum(per_col)[:-1]])
    rank = np.arange(block_col.shape[0]) - first_block[block_col]
    # Entry (block u, row r, col c) lands at start[u] + c * k * d + rank * d + r.
    start = first_block[block_col] * d * d
    r = np.arange(d)
    pos = (start[:, None, None] + r[None, None, :] * (per_col[block_col] * d)[:, None, None]
           + (rank * d)[:, None, None] + r[None, :, None])  # (U, row, col)
    col_count = np.repeat(per_col * d, d)
    indptr = np.concatenate([[0], np.cumsum(col_count)]).astype(np.int64)
    nnz = int(indptr[-1])
    indices = np.empty(nnz, np.int32)
    indices[pos.reshape(-1)] = np.broadcast_to(
        (blocks.block_row[:, None, None] * d + r[None, :, None]), pos.shape).reshape(-1)
    # Dropped entries (a fixed pose's block, edge_block -1) land in one extra bin, nnz: the
    # last row of the padded table, so one gather serves kept and dropped blocks alike.
    padded = np.concatenate([pos.reshape(-1, d * d), np.full((1, d * d), nnz, pos.dtype)])
    entry_position = padded[blocks.edge_block]
    diag_block = blocks.diagonal_block
    diagonal_position = pos[np.repeat(diag_block, d), np.tile(r, num_free), np.tile(r, num_free)]
    grad_pose = blocks.edge_slots
    gradient_position = np.where(grad_pose[:, :, None] >= 0, grad_pose[:, :, None] * d + r,
                                 num_vars).reshape(-1)
    return SparsityPattern(num_vars, d, blocks.slot, indptr, indices,
                           entry_position.reshape(-1), diagonal_position, gradient_position)


def _compiled_expansion(kernels, blocks: BlockStructure, d: int  # noqa: ANN001 - a module
                        ) -> tuple[np.ndarray, ...]:
    """Return the arrays of :func:`expand_pattern`, from the compiled kernel."""
    return kernels.expand_pattern(
        kernel_indices(blocks.block_row), kernel_indices(blocks.block_col),
        kernel_indices(blocks.per_col), kernel_indices(blocks.edge_block),
        kernel_indices(blocks.diagonal_block), kernel_indices(blocks.edge_slots), d)


def build_pattern(edge_i: np.ndarray, edge_j: np.ndarray, fixed: np.ndarray,
                  tangent_size: int) -> SparsityPattern:
    """Compute the sparsity pattern of ``H`` for edges between poses, some held fixed.

    The work is done on pose blocks (:func:`block_structure`), then every block is expanded
    into its ``d x d`` entries (:func:`expand_pattern`).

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
    return expand_pattern(block_structure(edge_i, edge_j, fixed), tangent_size)


def weighted_information(information: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """Return ``W = w * Omega`` per edge (``Omega`` itself without weights)."""
    return information if weights is None else information * weights[:, None, None]


def gradient_blocks(a: np.ndarray, b: np.ndarray, omega: np.ndarray, errors: np.ndarray
                    ) -> np.ndarray:
    """Return the per-edge blocks of ``b``, ``(M, 2, d)``: ``A^T W e`` and ``B^T W e``."""
    kernels = compiled()
    if kernels is not None:
        return kernels.gradient_blocks(kernel_floats(a), kernel_floats(b), kernel_floats(omega),
                                       kernel_floats(errors))
    w_e = (omega @ errors[:, :, None])  # (M, d, 1)
    return np.stack([(np.swapaxes(a, 1, 2) @ w_e)[..., 0],
                     (np.swapaxes(b, 1, 2) @ w_e)[..., 0]], 1)


def hessian_blocks(a: np.ndarray, b: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Return the per-edge blocks of ``H``, ``(M, 4, d, d)``: ii, ij, ji, jj."""
    kernels = compiled()
    if kernels is not None:
        return kernels.hessian_blocks(kernel_floats(a), kernel_floats(b), kernel_floats(omega))
    at_w = np.swapaxes(a, 1, 2) @ omega
    h_ij = at_w @ b
    return np.stack([at_w @ a, h_ij, np.swapaxes(h_ij, 1, 2),
                     np.swapaxes(b, 1, 2) @ omega @ b], 1)


def edge_blocks(a: np.ndarray, b: np.ndarray, information: np.ndarray, errors: np.ndarray,
                weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return the per-edge blocks of ``H`` ``(M, 4, d, d)`` and of ``b`` ``(M, 2, d)``.

    ``H_ii = A^T W A``, ``H_ij = A^T W B``, ``H_ji = H_ij^T``, ``H_jj = B^T W B``,
    ``b_i = A^T W e``, ``b_j = B^T W e`` with ``W = w * Omega`` (``w`` optional per-edge
    weights, as used by robust kernels).
    """
    omega = weighted_information(information, weights)
    return hessian_blocks(a, b, omega), gradient_blocks(a, b, omega, errors)


def _scatter_add(positions: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Return ``values`` summed by position into ``size`` bins (position ``size``: dropped)."""
    kernels = compiled()
    if kernels is not None:
        return kernels.scatter_add(kernel_indices(positions), kernel_floats(values).reshape(-1),
                                   size)
    return np.bincount(positions, weights=values.reshape(-1), minlength=size + 1)[:size]


def fill_hessian(pattern: SparsityPattern, h_blocks: np.ndarray) -> np.ndarray:
    """Sum edge blocks into the CSC data of ``H`` (values in ``pattern``'s order)."""
    return _scatter_add(pattern.entry_position, h_blocks, pattern.nnz)


def fill_gradient(pattern: SparsityPattern, g_blocks: np.ndarray) -> np.ndarray:
    """Sum edge blocks into the dense gradient ``b`` of the free variables."""
    return _scatter_add(pattern.gradient_position, g_blocks, pattern.num_vars)


def _kernel_weights(weights: np.ndarray | None) -> np.ndarray:
    """Return per-edge weights for the kernels: an empty array stands for none."""
    return np.zeros(0) if weights is None else kernel_floats(weights)


def hessian_values(pattern: SparsityPattern, a: np.ndarray, b: np.ndarray,
                   information: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Return the CSC data of ``H`` for Jacobians ``A, B`` and ``W = w * Omega`` per edge.

    The same as ``fill_hessian(pattern, hessian_blocks(a, b, weighted_information(...)))``;
    the compiled kernel sums every edge's blocks straight into the values.
    """
    kernels = compiled()
    if kernels is not None:
        return kernels.hessian_values(kernel_floats(a), kernel_floats(b),
                                      kernel_floats(information), _kernel_weights(weights),
                                      kernel_indices(pattern.entry_position), pattern.nnz)
    return fill_hessian(pattern, hessian_blocks(a, b, weighted_information(information, weights)))


def gradient_values(pattern: SparsityPattern, a: np.ndarray, b: np.ndarray,
                    information: np.ndarray, errors: np.ndarray,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """Return ``b`` over the free variables (see :func:`hessian_values`)."""
    kernels = compiled()
    if kernels is not None:
        return kernels.gradient_values(kernel_floats(a), kernel_floats(b),
                                       kernel_floats(information), _kernel_weights(weights),
                                       kernel_floats(errors),
                                       kernel_indices(pattern.gradient_position),
                                       pattern.num_vars)
    omega = weighted_information(information, weights)
    return fill_gradient(pattern, gradient_blocks(a, b, omega, errors))


def fill(pattern: SparsityPattern, h_blocks: np.ndarray, g_blocks: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray]:
    """Sum edge blocks into the CSC data of ``H`` and the dense ``b``.

    Returns
    -------
    tuple of np.ndarray
        ``(h_data, b)``: values in ``pattern``'s CSC order, and the gradient vector.

    """
    return fill_hessian(pattern, h_blocks), fill_gradient(pattern, g_blocks)


def expand_step(pattern: SparsityPattern, dx: np.ndarray, num_poses: int) -> np.ndarray:
    """Return per-pose increments ``(N, d)`` from the reduced step; fixed poses get zero."""
    d = pattern.tangent_size
    out = np.zeros((num_poses, d))
    free = pattern.slot >= 0
    out[free] = dx.reshape(-1, d)
    return out
