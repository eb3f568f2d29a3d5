"""Compiled (numba) kernels for the solver's per-edge work: one loop over the edges each.

The numpy functions in :mod:`~graph_slam_backend.solver.residuals` and
:mod:`~graph_slam_backend.solver.linear_system` are the reference and the fallback; these
compute the same quantities edge by edge, without the temporaries and per-call overhead of
batched numpy (about 1 us per SE(3) edge there):

* from :mod:`~graph_slam_backend.solver.compiled_residuals`: ``se2_edges``, ``se3_edges``
  (errors and, on request, the Jacobians ``A, B``, with the poses gathered inside the loop),
  ``weighted_squares`` (``e^T Omega e``) and ``se3_retract``;
* :func:`hessian_values`, :func:`gradient_values`: ``J^T W J`` and ``J^T W e`` per edge
  (``W = w Omega``), summed straight into the CSC values of ``H`` and into ``b`` through
  the pattern's index maps (the same additions, in the same order, as the reference
  ``bincount``); one compiled loop per size (``d`` = 2, 3, 6 and a generic one), picked
  in Python per call;
* :func:`hessian_blocks`, :func:`gradient_blocks` (the same kernels with the identity map:
  every entry in its own slot) and :func:`scatter_add`, for the public block functions;
* :func:`expand_pattern`: a block structure's scalar CSC pattern and index maps.

This module is the namespace the dispatch hands out (all of them, and :func:`warm`).

Every kernel is ``@njit(cache=True, nogil=True)`` (:mod:`~graph_slam_backend.solver.jit`):
no ``fastmath`` (the results match the numpy ones to rounding) and no ``parallel`` (numba's
threading layer stays unused). Without numba the module still imports (``AVAILABLE`` is
false) and the functions are plain Python.
Which implementation the solver uses is decided by
:mod:`~graph_slam_backend.solver.kernel_dispatch`; where the cache lives, by
:mod:`~graph_slam_backend.solver.kernel_cache`.

Warm the cache (``make`` does this after installing)::

    python -m graph_slam_backend.solver.compiled_kernels --warm
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import numpy as np

from graph_slam_backend.solver.compiled_residuals import (
    se2_edges,
    se3_edges,
    se3_retract,
    weighted_squares,
)
from graph_slam_backend.solver.compiled_tree import (
    back_substitute,
    copy_runs,
    elimination_tree,
    factor_cliques,
    find_cliques,
    postorder,
    symbolic_structure,
)
from graph_slam_backend.solver.jit import AVAILABLE, LOCATION
from graph_slam_backend.solver.jit import jit as _jit
from graph_slam_backend.solver.kernel_cache import cache_is_warm, write_warm_stamp

__all__ = ["AVAILABLE", "KERNELS", "back_substitute", "copy_runs", "elimination_tree",
           "expand_pattern", "factor_cliques",
           "find_cliques", "gradient_blocks", "gradient_values", "hessian_blocks",
           "hessian_values", "main", "postorder", "scatter_add", "se2_edges", "se3_edges",
           "se3_retract", "symbolic_structure", "warm", "weighted_squares"]


def _make_hessian_values(size: int) -> Callable:
    """Return the fused ``H`` kernel for ``d = size`` (``0``: any ``d``).

    One loop over the edges with everything inline: per edge ``A^T W`` and ``B^T W``
    (``W = w_n Omega_n``), then ``A^T W A``, ``A^T W B`` (its transpose for ``ji``) and
    ``B^T W B`` added straight through ``entry_position``. A size known at compile time
    lets LLVM unroll the ``d x d`` products, and no helper is called per edge: a call to
    another compiled function, with its array arguments, cost more than the products.
    """

    @_jit
    def kernel(a, b, information, weights, entry_position, nnz):  # noqa: ANN001, ANN202
        m = a.shape[0]
        d = size if size > 0 else a.shape[1]
        dd = d * d
        out = np.zeros(nnz + 1)
        atw, btw, hij = np.empty((d, d)), np.empty((d, d)), np.empty((d, d))
        weighted = weights.shape[0] > 0
        for n in range(m):
            scale = weights[n] if weighted else 1.0  # times 1.0: exact, Omega itself
            for r in range(d):
                for c in range(d):
                    sa = 0.0
                    sb = 0.0
                    for k in range(d):
                        w = information[n, k, c] * scale
                        sa += a[n, k, r] * w
                        sb += b[n, k, r] * w
                    atw[r, c] = sa
                    btw[r, c] = sb
            base = n * 4 * dd
            for r in range(d):
                for c in range(d):
                    s_ii = 0.0
                    s_ij = 0.0
                    s_jj = 0.0
                    for k in range(d):
                        s_ii += atw[r, k] * a[n, k, c]
                        s_ij += atw[r, k] * b[n, k, c]
                        s_jj += btw[r, k] * b[n, k, c]
                    hij[r, c] = s_ij
                    out[entry_position[base + r * d + c]] += s_ii
                    out[entry_position[base + 3 * dd + r * d + c]] += s_jj
            for r in range(d):
                for c in range(d):
                    out[entry_position[base + dd + r * d + c]] += hij[r, c]
                    out[entry_position[base + 2 * dd + r * d + c]] += hij[c, r]
        return out[:nnz]

    return kernel


def _make_gradient_values(size: int) -> Callable:
    """Return the fused ``b`` kernel for ``d = size`` (``0``: any ``d``), as above."""

    @_jit
    def kernel(a, b, information, weights, errors, gradient_position,  # noqa: ANN001, ANN202
               num_vars):
        m = a.shape[0]
        d = size if size > 0 else a.shape[1]
        out = np.zeros(num_vars + 1)
        we = np.empty(d)
        weighted = weights.shape[0] > 0
        for n in range(m):
            scale = weights[n] if weighted else 1.0
            for k in range(d):
                s = 0.0
                for c in range(d):
                    s += information[n, k, c] * scale * errors[n, c]
                we[k] = s
            base = n * 2 * d
            for r in range(d):
                s_i = 0.0
                s_j = 0.0
                for k in range(d):
                    s_i += a[n, k, r] * we[k]
                    s_j += b[n, k, r] * we[k]
                out[gradient_position[base + r]] += s_i
                out[gradient_position[base + d + r]] += s_j
        return out[:num_vars]

    return kernel


_SIZES = (2, 3, 6)
_HESSIAN_VARIANTS = {size: _make_hessian_values(size) for size in (*_SIZES, 0)}
_GRADIENT_VARIANTS = {size: _make_gradient_values(size) for size in (*_SIZES, 0)}


def _variant(variants: dict, d: int) -> Callable:
    """Return the kernel specialized for ``d`` (2, 3, 6), else the generic one."""
    return variants[d if d in _SIZES else 0]


def hessian_values(a: np.ndarray, b: np.ndarray, information: np.ndarray, weights: np.ndarray,
                   entry_position: np.ndarray, nnz: int) -> np.ndarray:
    """Return the CSC values of ``H``: every edge's blocks summed through ``entry_position``.

    ``entry_position`` is the pattern's map of the ``M * 4 * d * d`` block entries (ii, ij,
    ji, jj, row-major) to the value array, ``nnz`` for a fixed pose's entry (dropped);
    ``weights`` per edge, or empty for none.
    """
    return _variant(_HESSIAN_VARIANTS, a.shape[1])(a, b, information, weights, entry_position,
                                                   nnz)


def gradient_values(a: np.ndarray, b: np.ndarray, information: np.ndarray, weights: np.ndarray,
                    errors: np.ndarray, gradient_position: np.ndarray, num_vars: int
                    ) -> np.ndarray:
    """Return ``b``: every edge's ``A^T W e``, ``B^T W e`` summed through ``gradient_position``."""
    return _variant(_GRADIENT_VARIANTS, a.shape[1])(a, b, information, weights, errors,
                                                    gradient_position, num_vars)


def hessian_blocks(a: np.ndarray, b: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Return the per-edge blocks ``(M, 4, d, d)`` of ``H``: ii, ij, ji, jj.

    The fused kernel with the identity map: every entry lands in its own slot.
    """
    m, d = a.shape[0], a.shape[1]
    size = m * 4 * d * d
    return hessian_values(a, b, omega, np.zeros(0), np.arange(size, dtype=np.int64),
                          size).reshape(m, 4, d, d)


def gradient_blocks(a: np.ndarray, b: np.ndarray, omega: np.ndarray, errors: np.ndarray
                    ) -> np.ndarray:
    """Return the per-edge blocks ``(M, 2, d)`` of ``b`` (the fused kernel, identity map)."""
    m, d = a.shape[0], a.shape[1]
    size = m * 2 * d
    return gradient_values(a, b, omega, np.zeros(0), errors, np.arange(size, dtype=np.int64),
                           size).reshape(m, 2, d)


@_jit
def scatter_add(positions, values, size):  # noqa: ANN001, ANN201
    """Return ``bincount(positions, values, minlength=size + 1)[:size]``: one pass, in order."""
    out = np.zeros(size + 1)
    for k in range(positions.shape[0]):
        out[positions[k]] += values[k]
    return out[:size]


@_jit
def expand_pattern(block_row, block_col, per_col, edge_block, diagonal_block,  # noqa: ANN001, ANN201
                   edge_slots, d):
    """Return ``indptr, indices, entry_position, diagonal_position, gradient_position``.

    The scalar pattern of a block structure, entry by entry, as the reference
    ``linear_system.expand_pattern`` computes it with arrays: block ``u`` (the ``rank``-th
    of the ``k`` blocks of its column) puts its entry ``(r, c)`` at
    ``start[u] + c * k * d + rank * d + r``.
    """
    num_free, num_blocks = per_col.shape[0], block_row.shape[0]
    dd = d * d
    first = np.zeros(num_free + 1, np.int64)
    for f in range(num_free):
        first[f + 1] = first[f] + per_col[f]
    indptr = np.zeros(num_free * d + 1, np.int64)
    for f in range(num_free):
        for c in range(d):
            indptr[f * d + c + 1] = indptr[f * d + c] + per_col[f] * d
    nnz = indptr[num_free * d]
    indices = np.empty(nnz, np.int32)
    table = np.empty((num_blocks + 1, dd), np.int64)  # the last row: dropped entries
    for u in range(num_blocks):
        col = block_col[u]
        k = per_col[col]
        start = first[col] * dd + (u - first[col]) * d
        for r in range(d):
            for c in range(d):
                p = start + c * k * d + r
                table[u, r * d + c] = p
                indices[p] = block_row[u] * d + r
    table[num_blocks, :] = nnz
    entry_position = np.empty(edge_block.shape[0] * dd, np.int64)
    for e in range(edge_block.shape[0]):
        u = edge_block[e] if edge_block[e] >= 0 else num_blocks
        for q in range(dd):
            entry_position[e * dd + q] = table[u, q]
    diagonal_position = np.empty(num_free * d, np.int64)
    for f in range(num_free):
        for r in range(d):
            diagonal_position[f * d + r] = table[diagonal_block[f], r * d + r]
    num_vars = num_free * d
    gradient_position = np.empty(edge_slots.shape[0] * 2 * d, np.int64)
    for m in range(edge_slots.shape[0]):
        for side in range(2):
            slot = edge_slots[m, side]
            for r in range(d):
                gradient_position[(m * 2 + side) * d + r] = slot * d + r if slot >= 0 else num_vars
    return indptr, indices, entry_position, diagonal_position, gradient_position


KERNELS = (se2_edges, se3_edges, *_HESSIAN_VARIANTS.values(), *_GRADIENT_VARIANTS.values(),
           scatter_add, expand_pattern, weighted_squares, se3_retract,
           symbolic_structure, elimination_tree, postorder, find_cliques, factor_cliques,
           back_substitute, copy_runs)
"""The entry points, in the order :func:`warm` compiles them."""


def _fused_warm_calls() -> list[tuple[Callable, tuple]]:
    """Return one call of each size variant of the fused ``H`` and ``b`` kernels."""
    calls = []
    for size in (*_SIZES, 1):  # 1: the generic kernels
        jac, info, err = np.zeros((1, size, size)), np.eye(size)[None].copy(), np.zeros((1, size))
        entries, gradient = np.zeros(4 * size * size, np.int64), np.zeros(2 * size, np.int64)
        calls += [(hessian_values, (jac, jac, info, np.zeros(0), entries, 1)),
                  (gradient_values, (jac, jac, info, np.zeros(0), err, gradient, 1))]
    return calls


def _warm_calls() -> list[tuple[Callable, tuple]]:
    """Return one call per entry point with arguments of the types the solver passes."""
    poses3 = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    poses2 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1]])
    ei, ej = np.array([0], np.int64), np.array([1], np.int64)
    entries = np.zeros(4 * 36, np.int64)
    return [(se2_edges, (poses2, ei, ej, poses2[1:].copy(), True)),
            (se3_edges, (poses3, ei, ej, poses3[1:].copy(), True)),
            *_fused_warm_calls(),
            (scatter_add, (entries, np.zeros(entries.shape[0]), 1)),
            (expand_pattern, (ei, ei, np.array([1], np.int64), np.array([0, -1, -1, -1]),
                              ei, np.array([[0, -1]], np.int64), 6)),
            (weighted_squares, (np.zeros((1, 6)), np.eye(6)[None].copy())),
            (se3_retract, (poses3, np.zeros((2, 6)))),
            *_tree_warm_calls()]


def _tree_warm_calls() -> list[tuple[Callable, tuple]]:
    """Return one call of each Bayes-tree kernel: one clique of two poses, ``d = 3``."""
    i64 = np.zeros(0, np.int64)
    zero, pair = np.zeros(1, np.int64), np.array([0, 1], np.int64)
    parent = np.array([1, -1], np.int64)
    blocks = np.stack([2.0 * np.eye(3), 2.0 * np.eye(3), np.eye(3)])
    factor_args = (3, zero, np.array([1], np.int64), np.zeros(2, np.int64), i64,
                   np.array([-1], np.int64), np.array([0, 3], np.int64),
                   np.array([0, 1, 1], np.int64), np.array([0, 1, 0], np.int64), blocks,
                   np.array([0, 2], np.int64), pair, np.zeros((2, 3)), np.zeros(2, np.int64),
                   zero, i64, i64, i64, np.zeros(1), zero, 42, zero, 0)
    pool = np.concatenate([np.eye(6).reshape(-1), np.zeros(6)])
    return [(symbolic_structure, (2, np.array([0, 1, 1], np.int64), np.array([1], np.int64))),
            (elimination_tree, (2, np.array([0, 0, 1], np.int64), np.array([0], np.int64))),
            (postorder, (parent,)),
            (find_cliques, (parent, np.array([1, 0], np.int64), 16, 2)),
            (factor_cliques, factor_args),
            (back_substitute, (3, zero, np.array([2], np.int64), zero, zero, zero, zero, pair,
                               _array_list([pool]), np.zeros((2, 3)))),
            (copy_runs, (np.zeros(2), zero, pool, zero, zero))]


def _array_list(arrays: list[np.ndarray]):  # noqa: ANN202 - numba's typed List
    from numba.typed import List

    return List(arrays)


def _kernel_name(fn) -> str:  # noqa: ANN001 - a numba dispatcher
    """Return a kernel's name; a size variant's with its size (``any`` for the generic one)."""
    for name, variants in (("hessian_values", _HESSIAN_VARIANTS),
                           ("gradient_values", _GRADIENT_VARIANTS)):
        for size, variant in variants.items():
            if variant is fn:
                return f"{name}_{size or 'any'}"
    return fn.py_func.__name__


def warm() -> dict[str, object]:
    """Compile every kernel (or load it from the cache) and record a warm cache.

    Returns
    -------
    dict
        ``seconds`` spent, ``compiled`` (kernels that missed the cache), ``cache`` (where
        it is, or ``None``), ``stamp`` (whether the warm stamp was written).

    Raises
    ------
    RuntimeError
        When numba is not importable.

    """
    if not AVAILABLE:
        raise RuntimeError("numba is not importable: the compiled kernels are unavailable")
    start = time.perf_counter()
    for fn, args in _warm_calls():
        fn(*args)
    compiled = [_kernel_name(fn) for fn in KERNELS if sum(fn.stats.cache_misses.values())]
    stamp = (not compiled and cache_is_warm(LOCATION)) or write_warm_stamp(LOCATION)
    return {"seconds": time.perf_counter() - start, "compiled": compiled,
            "cache": None if LOCATION.directory is None else str(LOCATION.directory),
            "cache_origin": LOCATION.origin, "stamp": stamp}


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--warm`` compiles the kernels into the cache and reports."""
    parser = argparse.ArgumentParser(description="graph_slam_backend compiled kernels")
    parser.add_argument("--warm", action="store_true", help="compile into the JIT cache")
    args = parser.parse_args(argv)
    if not AVAILABLE:
        print("compiled kernels: numba not importable, the numpy kernels are used")
        return 0
    if not args.warm:
        parser.print_help()
        return 0
    report = warm()
    stamp = "written" if report["stamp"] else "not written"
    print(f"compiled kernels: {len(KERNELS)} ready in {report['seconds']:.2f} s, "
          f"{len(report['compiled'])} compiled, cache {report['cache']} "
          f"({report['cache_origin']}), warm stamp {stamp}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
