"""The partial Cholesky factorization of a clique's front, by LAPACK and BLAS in place.

A front is the dense symmetric matrix ``F = [F11 F12; F21 F22]`` over a clique's ``f``
frontal then ``s`` separator scalars, stored row-major in a flat buffer with row length
``m = f + s``, **lower triangle only** (the upper one is not read, and stays as it was).
:func:`partial_cholesky` overwrites it with

* ``L11`` (lower, ``L11 L11^T = F11``) in the frontal rows,
* ``L21 = F21 L11^-T`` in the separator rows' frontal columns,
* the lower triangle of the update ``U = F22 - L21 L21^T`` in the separator block,

by ``dpotrf``, ``dtrsm`` and ``dsyrk``: ``f^3/3 + f^2 s + f s^2`` flops, where the general
solve and full product that numpy offers inside numba take about twice as many, and no
copies.  A row-major matrix is its column-major transpose, so the row-major lower triangle
is LAPACK's column-major upper one (``uplo = 'U'``) and ``F21`` is seen as ``F12``.

With numba, the routines are scipy's own (``scipy.linalg.cython_lapack`` and
``cython_blas``), called through symbols registered with LLVM under fixed names: the code
that numba caches refers to them by name, and the address is bound again in every process
when this module is imported.  Without numba the same factorization runs through
:mod:`scipy.linalg`, equal to rounding.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.solver.jit import NUMBA
from graph_slam_backend.solver.jit import jit as _jit

__all__ = ["partial_cholesky"]

_ROUTINES = (("scipy.linalg.cython_lapack", "dpotrf", 5),
             ("scipy.linalg.cython_blas", "dtrsm", 11),
             ("scipy.linalg.cython_blas", "dsyrk", 10))
"""Module, name and number of (pointer) arguments of each routine called."""


def _bind_routines() -> tuple:
    """Register the routines' addresses under ``graph_slam_backend_<name>``; return them."""
    import llvmlite.binding as llvm
    from numba import types
    from numba.extending import get_cython_function_address

    bound = []
    for module, name, count in _ROUTINES:
        symbol = f"graph_slam_backend_{name}"
        llvm.add_symbol(symbol, get_cython_function_address(module, name))
        bound.append(types.ExternalFunction(symbol, types.void(*([types.voidptr] * count))))
    return tuple(bound)


if NUMBA is not None:
    _dpotrf, _dtrsm, _dsyrk = _bind_routines()

    @_jit
    def partial_cholesky(buf, f, s):  # noqa: ANN001, ANN201 - compiled
        """Factor the front in ``buf[:(f+s)**2]`` in place (module doc); return LAPACK's info.

        ``0``: done; ``> 0``: ``F11`` is not positive definite (the buffer is then partly
        overwritten).
        """
        m = f + s
        upper = np.array([ord("U")], np.uint8)
        trans = np.array([ord("T")], np.uint8)
        non_unit = np.array([ord("N")], np.uint8)
        left = np.array([ord("L")], np.uint8)
        dims = np.array([f, s, m], np.int32)
        scalars = np.array([1.0, -1.0])
        info = np.zeros(1, np.int32)
        if f:
            _dpotrf(upper.ctypes, dims[0:].ctypes, buf.ctypes, dims[2:].ctypes, info.ctypes)
        if info[0] or not (f and s):
            return info[0]
        below = buf[f * m:]
        # L11 X = F12 (column-major: U^T X = B): X = L21^T, in place of F21
        _dtrsm(left.ctypes, upper.ctypes, trans.ctypes, non_unit.ctypes, dims[0:].ctypes,
               dims[1:].ctypes, scalars[0:].ctypes, buf.ctypes, dims[2:].ctypes,
               below.ctypes, dims[2:].ctypes)
        # F22 - L21 L21^T, lower triangle (column-major: C - X^T X, upper)
        _dsyrk(upper.ctypes, trans.ctypes, dims[1:].ctypes, dims[0:].ctypes,
               scalars[1:].ctypes, below.ctypes, dims[2:].ctypes, scalars[0:].ctypes,
               below[f:].ctypes, dims[2:].ctypes)
        return 0

else:

    def partial_cholesky(buf, f, s):  # noqa: ANN001, ANN201 - the same in scipy
        """Factor the front in ``buf[:(f+s)**2]`` in place (module doc); return an info code.

        ``0``: done; ``1``: ``F11`` is not positive definite.
        """
        from scipy.linalg import LinAlgError, cholesky, solve_triangular

        m = f + s
        front = buf[:m * m].reshape(m, m)
        if not f:
            return 0
        try:
            l11 = cholesky(front[:f, :f], lower=True, check_finite=False)
        except LinAlgError:
            return 1
        front[:f, :f] = np.tril(l11) + np.triu(front[:f, :f], 1)
        if s:
            l21t = solve_triangular(l11, front[f:, :f].T, lower=True, check_finite=False)
            front[f:, :f] = l21t.T
            front[f:, f:] -= np.tril(l21t.T @ l21t)
        return 0
