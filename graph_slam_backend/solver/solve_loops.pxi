# The Bayes tree's back-substitution, loop by loop: the whole tree, or iSAM2's partial
# ("wildfire") solution update (included by loops.pyx).  The twins of
# solver/tree_solve.py (plain Python, the reference and fallback; its module doc states
# what is solved): the same operations in the same order, so the two agree to rounding.

cdef double** _chunk_pointers(list chunks) except NULL:
    """Return a malloc'd array of the chunks' data pointers (the caller frees it)."""
    cdef Py_ssize_t count = len(chunks), k
    cdef double** pools = <double**>malloc(max(count, 1) * sizeof(double*))
    cdef double[::1] view
    if pools == NULL:
        raise MemoryError()
    for k in range(count):
        view = chunks[k]
        pools[k] = &view[0] if view.shape[0] else NULL
    return pools


cdef inline void _solve_clique(Py_ssize_t d, int64_t c, const int64_t[::1] nf,
                               const int64_t[::1] ns, const int64_t[::1] var_off,
                               const int64_t[::1] chunk, const int64_t[::1] mat_off,
                               const int64_t[::1] var_pool, double** pools,
                               double[:, ::1] delta, double* rhs, double* x) noexcept nogil:
    """Write clique ``c``'s frontal solution into ``x`` (``nf[c] * d``), separator as held."""
    cdef const double* pool = pools[chunk[c]]
    cdef Py_ssize_t f = nf[c] * d, s = ns[c] * d, m, o, i, k, t, row, v0
    cdef int64_t pose
    cdef double xs
    m = f + s
    o = mat_off[c]
    for i in range(f):
        rhs[i] = pool[o + m * f + i]
    v0 = var_off[c]
    for k in range(ns[c]):
        pose = var_pool[v0 + nf[c] + k]
        for t in range(d):
            xs = delta[pose, t]
            if xs != 0.0:
                row = o + (f + k * d + t) * f
                for i in range(f):
                    rhs[i] -= pool[row + i] * xs
    for t in range(f - 1, -1, -1):  # L11^T x = rhs, by rows of L11 (contiguous)
        x[t] = rhs[t] / pool[o + t * f + t]
        row = o + t * f
        for i in range(t):
            rhs[i] -= pool[row + i] * x[t]


def back_substitute(Py_ssize_t d, const int64_t[::1] order, const int64_t[::1] nf,
                    const int64_t[::1] ns, const int64_t[::1] var_off,
                    const int64_t[::1] chunk, const int64_t[::1] mat_off,
                    const int64_t[::1] var_pool, list chunks, double[:, ::1] delta):
    """Solve ``L^T x = y`` clique by clique, parents first; write ``delta[pose]`` in place.

    ``order``: clique slots, every parent before its children.  Clique ``c`` holds its
    frontal then separator poses at ``var_pool[var_off[c]:]`` and ``[L11; L21]`` then ``y``
    at ``chunks[chunk[c]][mat_off[c]:]`` (a list of float64 arrays).
    """
    cdef Py_ssize_t q, k, t, widest = 1
    cdef int64_t c
    for q in range(order.shape[0]):
        widest = max(widest, nf[order[q]] * d)
    cdef double[::1] rhs = np.empty(widest)
    cdef double[::1] x = np.empty(widest)
    cdef double** pools = _chunk_pointers(chunks)
    try:
        with nogil:
            for q in range(order.shape[0]):
                c = order[q]
                _solve_clique(d, c, nf, ns, var_off, chunk, mat_off, var_pool, pools, delta,
                              &rhs[0], &x[0])
                for k in range(nf[c]):
                    for t in range(d):
                        delta[var_pool[var_off[c] + k], t] = x[k * d + t]
    finally:
        free(pools)
    return np.asarray(delta)


def wildfire_substitute(Py_ssize_t d, const int64_t[::1] roots, int64_t fresh_from,
                        const int64_t[::1] first_child, const int64_t[::1] next_sibling,
                        const int64_t[::1] nf, const int64_t[::1] ns,
                        const int64_t[::1] var_off, const int64_t[::1] chunk,
                        const int64_t[::1] mat_off, const int64_t[::1] var_pool, list chunks,
                        double[:, ::1] delta, unsigned char[::1] changed, double threshold):
    """Solve the fresh cliques and the kept ones whose separator changed; return how many.

    ``roots``: the fresh cliques without a parent; a clique is fresh when its slot is at
    least ``fresh_from``.  ``changed`` (per pose, zeros on entry) is set for the frontal
    poses whose ``delta`` moved by more than ``threshold``; ``delta`` is written in place
    for every clique solved.
    """
    cdef Py_ssize_t slots = first_child.shape[0], widest = 1, c
    for c in range(slots):
        widest = max(widest, nf[c] * d)
    cdef double[::1] rhs = np.empty(widest)
    cdef double[::1] x = np.empty(widest)
    cdef int64_t[::1] stack = np.empty(max(slots, 1), np.int64)
    cdef double** pools = _chunk_pointers(chunks)
    cdef Py_ssize_t top = 0, solved = 0
    try:
        for c in range(roots.shape[0]):
            stack[top] = roots[c]
            top += 1
        with nogil:
            solved = _wildfire(d, stack, top, fresh_from, first_child, next_sibling, nf, ns,
                               var_off, chunk, mat_off, var_pool, pools, delta, changed,
                               threshold, &rhs[0], &x[0])
    finally:
        free(pools)
    return solved


cdef Py_ssize_t _wildfire(Py_ssize_t d, int64_t[::1] stack, Py_ssize_t top, int64_t fresh_from,
                          const int64_t[::1] first_child, const int64_t[::1] next_sibling,
                          const int64_t[::1] nf, const int64_t[::1] ns,
                          const int64_t[::1] var_off, const int64_t[::1] chunk,
                          const int64_t[::1] mat_off, const int64_t[::1] var_pool,
                          double** pools, double[:, ::1] delta, unsigned char[::1] changed,
                          double threshold, double* rhs, double* x) noexcept nogil:
    cdef Py_ssize_t solved = 0, k, t, v0
    cdef int64_t c, pose, child
    cdef bint moved
    cdef double step, diff
    while top > 0:
        top -= 1
        c = stack[top]
        v0 = var_off[c]
        if c < fresh_from:
            moved = False
            for k in range(ns[c]):
                if changed[var_pool[v0 + nf[c] + k]]:
                    moved = True
                    break
            if not moved:
                continue  # nor anything below: its children's separators lie in its own
        _solve_clique(d, c, nf, ns, var_off, chunk, mat_off, var_pool, pools, delta, rhs, x)
        solved += 1
        for k in range(nf[c]):
            pose = var_pool[v0 + k]
            step = 0.0
            for t in range(d):
                diff = x[k * d + t] - delta[pose, t]
                if diff < 0.0:
                    diff = -diff
                if diff > step:
                    step = diff
                delta[pose, t] = x[k * d + t]
            if step > threshold:
                changed[pose] = 1
        child = first_child[c]
        while child >= 0:
            stack[top] = child
            top += 1
            child = next_sibling[child]
    return solved
