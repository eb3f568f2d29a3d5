# The fill of H and b and the scalar sparsity pattern: one loop over the edges (included by
# loops.pyx).  The twins of solver/linear_system.py's numpy functions (the reference and
# fallback):
#
# * hessian_values, gradient_values: J^T W J and J^T W e per edge (W = w Omega), summed
#   straight into the CSC values of H and into b through the pattern's index maps: the same
#   additions, in the same order, as the reference bincount.  The edge loop is written once
#   (inline) and instantiated for d = 2, 3, 6 (sizes known to the C compiler, which unrolls
#   the d x d products) and for any d;
# * hessian_blocks, gradient_blocks (the same loops with the identity map: every entry in
#   its own slot) and scatter_add, for the public block functions;
# * expand_pattern: a block structure's scalar CSC pattern and index maps;
# * lower_pattern: the CSC pattern of index pairs, sorted and unique (ordering.py's twin).

from libc.stdint cimport int32_t, int64_t

import numpy as np


cdef inline void _hessian_loop(const double* a, const double* b, const double* information,
                               const double* weights, bint weighted, const int64_t* position,
                               Py_ssize_t m, double* out, double* scratch,
                               const Py_ssize_t d) noexcept nogil:
    """Sum every edge's ``A^T W A``, ``A^T W B`` (and its transpose), ``B^T W B`` into ``out``.

    ``scratch`` holds ``3 d^2`` doubles: ``A^T W``, ``B^T W`` and ``H_ij`` of one edge.
    """
    cdef Py_ssize_t dd = d * d, n, r, c, k, base
    cdef double* atw = scratch
    cdef double* btw = scratch + dd
    cdef double* hij = scratch + 2 * dd
    cdef const double* an
    cdef const double* bn
    cdef const double* on
    cdef const int64_t* pos
    cdef double scale, sa, sb, w, s_ii, s_ij, s_jj
    for n in range(m):
        an = a + n * dd
        bn = b + n * dd
        on = information + n * dd
        scale = weights[n] if weighted else 1.0  # times 1.0: exact, Omega itself
        for r in range(d):
            for c in range(d):
                sa = 0.0
                sb = 0.0
                for k in range(d):
                    w = on[k * d + c] * scale
                    sa = sa + an[k * d + r] * w
                    sb = sb + bn[k * d + r] * w
                atw[r * d + c] = sa
                btw[r * d + c] = sb
        pos = position + n * 4 * dd
        for r in range(d):
            for c in range(d):
                s_ii = 0.0
                s_ij = 0.0
                s_jj = 0.0
                for k in range(d):
                    s_ii = s_ii + atw[r * d + k] * an[k * d + c]
                    s_ij = s_ij + atw[r * d + k] * bn[k * d + c]
                    s_jj = s_jj + btw[r * d + k] * bn[k * d + c]
                hij[r * d + c] = s_ij
                out[pos[r * d + c]] += s_ii
                out[pos[3 * dd + r * d + c]] += s_jj
        for r in range(d):
            for c in range(d):
                out[pos[dd + r * d + c]] += hij[r * d + c]
                out[pos[2 * dd + r * d + c]] += hij[c * d + r]


cdef inline void _gradient_loop(const double* a, const double* b, const double* information,
                                const double* weights, bint weighted, const double* errors,
                                const int64_t* position, Py_ssize_t m, double* out,
                                double* we, const Py_ssize_t d) noexcept nogil:
    """Sum every edge's ``A^T W e`` and ``B^T W e`` into ``out``; ``we`` holds ``d`` doubles."""
    cdef Py_ssize_t dd = d * d, n, r, c, k
    cdef const double* an
    cdef const double* bn
    cdef const double* on
    cdef const double* en
    cdef const int64_t* pos
    cdef double scale, s, s_i, s_j
    for n in range(m):
        an = a + n * dd
        bn = b + n * dd
        on = information + n * dd
        en = errors + n * d
        scale = weights[n] if weighted else 1.0
        for k in range(d):
            s = 0.0
            for c in range(d):
                s = s + on[k * d + c] * scale * en[c]
            we[k] = s
        pos = position + n * 2 * d
        for r in range(d):
            s_i = 0.0
            s_j = 0.0
            for k in range(d):
                s_i = s_i + an[k * d + r] * we[k]
                s_j = s_j + bn[k * d + r] * we[k]
            out[pos[r]] += s_i
            out[pos[d + r]] += s_j


cdef Py_ssize_t _edge_size(const double[:, :, ::1] a, const double[:, :, ::1] b,
                           const double[:, :, ::1] information,
                           const double[::1] weights) except -1:
    """Return ``d``; raise ``ValueError`` unless the per-edge arrays agree in shape."""
    cdef Py_ssize_t m = a.shape[0], d = a.shape[1], k
    for k in range(3):
        if b.shape[k] != a.shape[k] or information.shape[k] != a.shape[k]:
            raise ValueError("A, B and the information must all be (M, d, d)")
    if a.shape[2] != d:
        raise ValueError("A, B and the information must all be (M, d, d)")
    if weights.shape[0] not in (0, m):
        raise ValueError("weights must be empty or have one entry per edge")
    return d


def hessian_values(const double[:, :, ::1] a, const double[:, :, ::1] b,
                   const double[:, :, ::1] information, const double[::1] weights,
                   const int64_t[::1] entry_position, Py_ssize_t nnz):
    """Return the CSC values of ``H``: every edge's blocks summed through ``entry_position``.

    ``entry_position`` is the pattern's map of the ``M * 4 * d * d`` block entries (ii, ij,
    ji, jj, row-major) to the value array, ``nnz`` for a fixed pose's entry (dropped);
    ``weights`` per edge, or empty for none.
    """
    cdef Py_ssize_t m = a.shape[0], d = _edge_size(a, b, information, weights)
    if entry_position.shape[0] != m * 4 * d * d:
        raise ValueError("entry_position must have M * 4 * d * d entries")
    out_array = np.zeros(nnz + 1)
    if m == 0:
        return out_array[:nnz]
    cdef double[::1] out = out_array
    cdef double[::1] scratch = np.empty(3 * d * d)
    cdef bint weighted = weights.shape[0] > 0
    cdef double one = 1.0
    cdef const double* w = &weights[0] if weighted else &one
    with nogil:
        if d == 3:
            _hessian_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                          &entry_position[0], m, &out[0], &scratch[0], 3)
        elif d == 6:
            _hessian_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                          &entry_position[0], m, &out[0], &scratch[0], 6)
        elif d == 2:
            _hessian_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                          &entry_position[0], m, &out[0], &scratch[0], 2)
        else:
            _hessian_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                          &entry_position[0], m, &out[0], &scratch[0], d)
    return out_array[:nnz]


def gradient_values(const double[:, :, ::1] a, const double[:, :, ::1] b,
                    const double[:, :, ::1] information, const double[::1] weights,
                    const double[:, ::1] errors, const int64_t[::1] gradient_position,
                    Py_ssize_t num_vars):
    """Return ``b``: every edge's ``A^T W e``, ``B^T W e`` summed through ``gradient_position``."""
    cdef Py_ssize_t m = a.shape[0], d = _edge_size(a, b, information, weights)
    if gradient_position.shape[0] != m * 2 * d or errors.shape[0] != m or errors.shape[1] != d:
        raise ValueError("errors must be (M, d) and gradient_position have M * 2 * d entries")
    out_array = np.zeros(num_vars + 1)
    if m == 0:
        return out_array[:num_vars]
    cdef double[::1] out = out_array
    cdef double[::1] we = np.empty(d)
    cdef bint weighted = weights.shape[0] > 0
    cdef double one = 1.0
    cdef const double* w = &weights[0] if weighted else &one
    with nogil:
        if d == 3:
            _gradient_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                           &errors[0, 0], &gradient_position[0], m, &out[0], &we[0], 3)
        elif d == 6:
            _gradient_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                           &errors[0, 0], &gradient_position[0], m, &out[0], &we[0], 6)
        elif d == 2:
            _gradient_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                           &errors[0, 0], &gradient_position[0], m, &out[0], &we[0], 2)
        else:
            _gradient_loop(&a[0, 0, 0], &b[0, 0, 0], &information[0, 0, 0], w, weighted,
                           &errors[0, 0], &gradient_position[0], m, &out[0], &we[0], d)
    return out_array[:num_vars]


def hessian_blocks(a, b, omega):
    """Return the per-edge blocks ``(M, 4, d, d)`` of ``H``: ii, ij, ji, jj.

    The fused loop with the identity map: every entry lands in its own slot.
    """
    m, d = a.shape[0], a.shape[1]
    size = m * 4 * d * d
    return hessian_values(a, b, omega, np.zeros(0), np.arange(size, dtype=np.int64),
                          size).reshape(m, 4, d, d)


def gradient_blocks(a, b, omega, errors):
    """Return the per-edge blocks ``(M, 2, d)`` of ``b`` (the fused loop, identity map)."""
    m, d = a.shape[0], a.shape[1]
    size = m * 2 * d
    return gradient_values(a, b, omega, np.zeros(0), errors, np.arange(size, dtype=np.int64),
                           size).reshape(m, 2, d)


def scatter_add(const int64_t[::1] positions, const double[::1] values, Py_ssize_t size):
    """Return ``bincount(positions, values, minlength=size + 1)[:size]``: one pass, in order."""
    if values.shape[0] != positions.shape[0]:
        raise ValueError("positions and values differ in length")
    out_array = np.zeros(size + 1)
    cdef double[::1] out = out_array
    cdef Py_ssize_t k
    with nogil:
        for k in range(positions.shape[0]):
            out[positions[k]] += values[k]
    return out_array[:size]


def expand_pattern(const int64_t[::1] block_row, const int64_t[::1] block_col,
                   const int64_t[::1] per_col, const int64_t[::1] edge_block,
                   const int64_t[::1] diagonal_block, const int64_t[:, ::1] edge_slots,
                   Py_ssize_t d):
    """Return ``indptr, indices, entry_position, diagonal_position, gradient_position``.

    The scalar pattern of a block structure, entry by entry, as the reference
    ``linear_system.expand_pattern`` computes it with arrays: block ``u`` (the ``rank``-th
    of the ``k`` blocks of its column) puts its entry ``(r, c)`` at
    ``start[u] + c * k * d + rank * d + r``.
    """
    cdef Py_ssize_t num_free = per_col.shape[0], num_blocks = block_row.shape[0]
    cdef Py_ssize_t dd = d * d, f, c, r, u, col, k, start, p, e, q, mm, side, slot
    first_array = np.zeros(num_free + 1, np.int64)
    indptr_array = np.zeros(num_free * d + 1, np.int64)
    cdef int64_t[::1] first = first_array, indptr = indptr_array
    for f in range(num_free):
        first[f + 1] = first[f] + per_col[f]
        for c in range(d):
            indptr[f * d + c + 1] = indptr[f * d + c] + per_col[f] * d
    cdef Py_ssize_t nnz = indptr[num_free * d], num_vars = num_free * d
    indices_array = np.empty(nnz, np.int32)
    table_array = np.empty((num_blocks + 1, dd), np.int64)  # the last row: dropped entries
    entry_array = np.empty(edge_block.shape[0] * dd, np.int64)
    diagonal_array = np.empty(num_free * d, np.int64)
    gradient_array = np.empty(edge_slots.shape[0] * 2 * d, np.int64)
    cdef int32_t[::1] indices = indices_array
    cdef int64_t[:, ::1] table = table_array
    cdef int64_t[::1] entry = entry_array, diagonal = diagonal_array, gradient = gradient_array
    with nogil:
        for u in range(num_blocks):
            col = block_col[u]
            k = per_col[col]
            start = first[col] * dd + (u - first[col]) * d
            for r in range(d):
                for c in range(d):
                    p = start + c * k * d + r
                    table[u, r * d + c] = p
                    indices[p] = <int32_t>(block_row[u] * d + r)
        for q in range(dd):
            table[num_blocks, q] = nnz
        for e in range(edge_block.shape[0]):
            u = edge_block[e] if edge_block[e] >= 0 else num_blocks
            for q in range(dd):
                entry[e * dd + q] = table[u, q]
        for f in range(num_free):
            for r in range(d):
                diagonal[f * d + r] = table[diagonal_block[f], r * d + r]
        for mm in range(edge_slots.shape[0]):
            for side in range(2):
                slot = edge_slots[mm, side]
                for r in range(d):
                    gradient[(mm * 2 + side) * d + r] = slot * d + r if slot >= 0 else num_vars
    return indptr_array, indices_array, entry_array, diagonal_array, gradient_array


def lower_pattern(Py_ssize_t n, const int64_t[::1] rows, const int64_t[::1] cols):
    """Return ``indptr, indices``: the ``n x n`` CSC pattern of the pairs ``(rows, cols)``.

    Each column's rows sorted and unique (repeated pairs once), as cvxopt's triplet
    constructor stores them: two counting sorts (by row, then stably by column) and one
    pass that drops repeats. The twin of ``ordering.lower_pattern``.
    """
    cdef Py_ssize_t m = rows.shape[0], k, t, c, q = 0
    cdef int64_t r, last
    if cols.shape[0] != m:
        raise ValueError("rows and cols differ in length")
    for k in range(m):
        if not (0 <= rows[k] < n and 0 <= cols[k] < n):
            raise ValueError("a pair lies outside the n x n pattern")
    row_start_array = np.zeros(n + 1, np.int64)
    col_start_array = np.zeros(n + 1, np.int64)
    indptr_array = np.zeros(n + 1, np.int64)
    by_row_array = np.empty(m, np.int64)
    indices_array = np.empty(m, np.int64)
    cdef int64_t[::1] row_start = row_start_array, col_start = col_start_array
    cdef int64_t[::1] indptr = indptr_array, by_row = by_row_array, indices = indices_array
    with nogil:
        for k in range(m):
            row_start[rows[k] + 1] += 1
            col_start[cols[k] + 1] += 1
        for c in range(n):
            row_start[c + 1] += row_start[c]
            col_start[c + 1] += col_start[c]
        for k in range(m):  # the pairs in row order (stable)
            by_row[row_start[rows[k]]] = k
            row_start[rows[k]] += 1
        for t in range(m):  # then by column: each column's rows come out sorted
            k = by_row[t]
            indices[col_start[cols[k]]] = rows[k]
            col_start[cols[k]] += 1
        t = 0
        for c in range(n):  # col_start[c] is now where column c + 1 begins
            last = -1
            while t < col_start[c]:
                r = indices[t]
                if r != last:
                    indices[q] = r
                    q += 1
                    last = r
                t += 1
            indptr[c + 1] = q
    return indptr_array, indices_array[:q]
