"""One fill-reducing ordering per graph structure, computed on the poses and shared.

The elimination order of ``H`` is decided on the pose graph (``N`` free poses, one node per
pose, an arc per non-zero off-diagonal block), not on the ``N d`` scalars: every pose's ``d``
variables are eliminated together, which is what a supernodal factorization does anyway, and
the graph is ``d^2`` times smaller. The order is approximate minimum degree: SuiteSparse AMD
through ``cvxopt.amd`` when cvxopt is importable (the same AMD CHOLMOD would run on the
scalars), else SuperLU's multiple minimum degree on ``A + A^T`` from scipy. The same node
order serves every system over the structure: Gauss-Newton's ``d = 3 / 6`` and the chordal
initialization's ``d = 2 / 3`` stages (see :func:`expand_ordering`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from graph_slam_backend.solver.cvxopt_csc import spmatrix_from_csc
from graph_slam_backend.solver.kernel_dispatch import compiled, kernel_indices
from graph_slam_backend.solver.linear_system import BlockStructure

if TYPE_CHECKING:
    import scipy.sparse as sp


def _lower_blocks(blocks: BlockStructure) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(rows, cols)`` of the blocks on and below the diagonal, column-major."""
    lower = blocks.block_row >= blocks.block_col
    return blocks.block_row[lower].astype(np.int64), blocks.block_col[lower].astype(np.int64)


def lower_pattern(n: int, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(indptr, indices)``: the ``n x n`` CSC pattern of the pairs ``(rows, cols)``.

    Each column's rows sorted and unique, as cvxopt's triplet constructor stores them (pairs
    may repeat). The compiled twin (``fill_loops.pxi``) does it in ``O(pairs + n)``.
    """
    rows, cols = kernel_indices(rows), kernel_indices(cols)
    kernels = compiled()
    if kernels is not None:
        return kernels.lower_pattern(n, rows, cols)
    if rows.size and not (0 <= min(rows.min(), cols.min()) and max(rows.max(), cols.max()) < n):
        raise ValueError("a pair lies outside the n x n pattern")
    key = np.unique(cols * n + rows)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(key // n, minlength=n), out=indptr[1:])
    return indptr, key % n


def _amd(n: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray | None:
    """AMD through cvxopt on a lower pattern, or ``None`` when cvxopt is not importable.

    The matrix is made from its CSC arrays (:func:`lower_pattern`,
    :mod:`~graph_slam_backend.solver.cvxopt_csc`) when cvxopt's C API allows, else from
    the triplets: the same pattern, so the same order.
    """
    try:
        import cvxopt
        import cvxopt.amd
    except ImportError:
        return None
    made = spmatrix_from_csc(n, n, *lower_pattern(n, rows, cols))
    if made is None:
        graph = cvxopt.spmatrix(1.0, cvxopt.matrix(rows), cvxopt.matrix(cols), (n, n))
    else:
        graph, values = made
        values[:] = 1.0
    return np.asarray(cvxopt.amd.order(graph, uplo="L"), dtype=np.int64).reshape(-1)


def minimum_degree(structure: sp.csc_matrix) -> np.ndarray:
    """SuperLU's multiple minimum degree on ``A + A^T`` of a square structure (scipy only).

    Returns ``order`` with ``order[k]`` the column eliminated ``k``-th. Only the structure
    matters: a diagonally dominant matrix with it is factored once.
    """
    import scipy.sparse as sp  # here: slow to import, unused with CHOLMOD
    from scipy.sparse.linalg import splu

    n = structure.shape[0]
    ones = sp.csc_matrix((np.ones(structure.nnz), structure.indices, structure.indptr),
                         shape=(n, n))
    ones = ones + sp.identity(n, format="csc") * (float(abs(ones).sum(0).max()) + 1.0)
    lu = splu(ones.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    # perm_c maps new to old columns the other way round from fancy indexing.
    return np.argsort(lu.perm_c).astype(np.int64)


def _superlu_order(blocks: BlockStructure) -> np.ndarray:
    """Minimum degree on the node graph."""
    import scipy.sparse as sp  # here: slow to import, unused with CHOLMOD

    n = blocks.num_free
    return minimum_degree(sp.csc_matrix((np.ones(blocks.block_row.shape[0]),
                                         (blocks.block_row, blocks.block_col)), shape=(n, n)))


def node_ordering(blocks: BlockStructure, method: str = "auto") -> np.ndarray:
    """Return a fill-reducing elimination order of the free poses.

    Parameters
    ----------
    blocks : BlockStructure
        The block structure of ``H``.
    method : str
        ``"auto"`` (AMD when cvxopt is importable, else MMD), ``"amd"`` or ``"mmd"``.

    Returns
    -------
    np.ndarray
        ``order[k]`` is the free pose eliminated ``k``-th, shape ``(num_free,)``.

    """
    if method not in ("auto", "amd", "mmd"):
        raise ValueError(f"unknown ordering {method!r}: expected auto, amd or mmd")
    if blocks.num_free == 0:
        return np.zeros(0, np.int64)
    if method != "mmd":
        order = _amd(blocks.num_free, *_lower_blocks(blocks))
        if order is not None:
            return order
        if method == "amd":
            raise ImportError("the amd ordering needs cvxopt")
    return _superlu_order(blocks)


def expand_ordering(order: np.ndarray, tangent_size: int) -> np.ndarray:
    """Return the scalar permutation for ``d x d`` blocks: each pose's variables in a row."""
    d = tangent_size
    return (np.asarray(order, np.int64)[:, None] * d + np.arange(d)).reshape(-1)


def pose_ordering(n: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Return a fill-reducing order of ``n`` poses joined by the pairs ``(rows, cols)``.

    AMD through cvxopt when importable, else SuperLU's minimum degree (as
    :func:`node_ordering`); pairs may repeat and self-pairs are ignored.
    """
    if n <= 2:
        return np.arange(n, dtype=np.int64)
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    keep = rows != cols
    diagonal = np.arange(n, dtype=np.int64)
    lo = np.concatenate([np.minimum(rows[keep], cols[keep]), diagonal])
    hi = np.concatenate([np.maximum(rows[keep], cols[keep]), diagonal])
    order = _amd(n, hi, lo)
    if order is not None:
        return order
    import scipy.sparse as sp  # here: slow to import, unused with CHOLMOD

    structure = sp.csc_matrix((np.ones(lo.size), (hi, lo)), shape=(n, n))
    return minimum_degree((structure + structure.T).tocsc())
