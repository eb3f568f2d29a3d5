"""Sparse symmetric positive definite solvers with the symbolic analysis done once.

Two back-ends share one interface (:class:`SparseCholesky`): ``analyze`` once per sparsity
pattern, then ``factorize`` and ``solve`` with new values every iteration. Both take real
symmetric values, or complex Hermitian ones when analyzed with ``complex_values=True`` (the
planar chordal stages of :mod:`~graph_slam_backend.solver.complex_stage`).

* ``"scipy"`` (default, always available): scipy has no sparse Cholesky, so this uses
  SuperLU in symmetric mode without pivoting (``diag_pivot_thresh=0``), which on a symmetric
  positive definite matrix performs the same elimination as a Cholesky factorization. The
  fill-reducing ordering (minimum degree on ``A + A^T``) is computed once by ``analyze``; each
  ``factorize`` permutes the new values with a precomputed index map and factors with the
  natural ordering.
* ``"cholmod"``: SuiteSparse CHOLMOD (supernodal Cholesky, AMD ordering) through ``cvxopt``,
  whose wheel ships CHOLMOD. cvxopt is GPL-3.0-or-later, so it is an optional extra and never a
  dependency of the package; when it is importable, ``"auto"`` picks it (it is several times
  faster here, see ``bench/``).
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.solver.cvxopt_csc import spmatrix_from_csc
from graph_slam_backend.solver.linear_system import SparsityPattern
from graph_slam_backend.solver.ordering import minimum_degree
from graph_slam_backend.solver.reach_solve import LowerFactor


class NotPositiveDefiniteError(ArithmeticError):
    """Raised when a factorization finds the matrix singular or indefinite."""


class SparseCholesky:
    """Interface: ``analyze(pattern)`` once, then ``factorize(data)`` and ``solve(rhs)``."""

    name = "abstract"

    def analyze(self, pattern: SparsityPattern, ordering: np.ndarray | None = None,
                complex_values: bool = False, supernodal: bool | None = True
                ) -> None:  # pragma: no cover - interface
        """Compute the symbolic structure for this pattern.

        ``ordering`` is a fill-reducing permutation of the variables (``ordering[k]`` is
        eliminated ``k``-th, see :mod:`graph_slam_backend.solver.ordering`); without it the
        back-end computes its own. With ``complex_values`` the values (and right sides)
        are complex and the matrix Hermitian. ``supernodal`` (CHOLMOD only): ``True`` a
        supernodal factorization, ``None`` CHOLMOD's choice by the flops per nonzero (it
        takes the simplicial one for small, sparse factors).
        """
        raise NotImplementedError

    def factorize(self, data: np.ndarray) -> None:  # pragma: no cover - interface
        """Factor the matrix with values ``data`` in the pattern's CSC order."""
        raise NotImplementedError

    def solve(self, rhs: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        """Solve with the last factorization; ``rhs`` of shape ``(n,)`` or ``(n, k)``."""
        raise NotImplementedError


class ScipyCholesky(SparseCholesky):
    """SuperLU in symmetric, pivot-free mode, with the ordering computed once."""

    name = "scipy"

    def analyze(self, pattern: SparsityPattern, ordering: np.ndarray | None = None,
                complex_values: bool = False, supernodal: bool | None = True) -> None:
        """Use ``ordering`` (else compute a minimum-degree one) and the map that applies it."""
        n = pattern.num_vars
        self._n = n
        self._dtype = complex if complex_values else float
        if n == 0:
            return
        if ordering is None:
            perm = minimum_degree(pattern.to_csc(np.ones(pattern.nnz)))
        else:
            perm = np.asarray(ordering, np.int64)
        probe = pattern.to_csc(np.arange(1, pattern.nnz + 1, dtype=float))
        permuted = probe[perm][:, perm].tocsc()
        permuted.sort_indices()
        self._perm = perm
        self._inverse_perm = np.argsort(perm)
        self._map = (permuted.data - 1).astype(np.int64)
        self._indices, self._indptr = permuted.indices, permuted.indptr

    def factorize(self, data: np.ndarray) -> None:
        """Factor with the stored ordering; raise on a zero or negative pivot."""
        if self._n == 0:
            return
        import scipy.sparse as sp  # here: slow to import, unused with CHOLMOD
        from scipy.sparse.linalg import splu

        a = sp.csc_matrix((data[self._map], self._indices, self._indptr),
                          shape=(self._n, self._n))

        try:
            self._lu = splu(a, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                            options={"SymmetricMode": True})
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise NotPositiveDefiniteError(str(exc)) from None
        diag_u = self._lu.U.diagonal().real  # Hermitian: the pivots are real
        if not np.all(diag_u > 0.0) or not np.all(np.isfinite(diag_u)):
            raise NotPositiveDefiniteError("matrix is not positive definite")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """Solve ``A x = rhs``."""
        if self._n == 0:
            return np.zeros_like(rhs, dtype=self._dtype)
        x = self._lu.solve(np.ascontiguousarray(rhs[self._perm], dtype=self._dtype))
        return x[self._inverse_perm]


class CholmodCholesky(SparseCholesky):
    """CHOLMOD through cvxopt: symbolic analysis once, numeric factorization per call."""

    name = "cholmod"

    def __init__(self) -> None:
        import cvxopt  # noqa: F401  (optional, GPL-3.0-or-later)
        import cvxopt.cholmod

        self._cvxopt = cvxopt
        self._cholmod = cvxopt.cholmod

    def analyze(self, pattern: SparsityPattern, ordering: np.ndarray | None = None,
                complex_values: bool = False, supernodal: bool | None = True) -> None:
        """Build the cvxopt matrix of the lower triangle once and run the symbolic analysis.

        The lower triangle's CSC arrays go straight into a cvxopt matrix
        (:mod:`~graph_slam_backend.solver.cvxopt_csc`), and every ``factorize`` gathers the
        values into it in place; without cvxopt's C API the triplets are passed in CSC order
        (cvxopt then stores the values in the order given) and each ``factorize`` sets them.
        With ``ordering`` CHOLMOD uses it as its only method (``nmethods=1``); without it
        CHOLMOD runs its own AMD.
        """
        cvxopt = self._cvxopt
        n = pattern.num_vars
        self._n = n
        self._dtype = complex if complex_values else float
        if n == 0:
            return
        cols = np.repeat(np.arange(n, dtype=pattern.indices.dtype), np.diff(pattern.indptr))
        self._lower = np.flatnonzero(pattern.indices >= cols)  # sorted positions
        rows_l = pattern.indices[self._lower]
        indptr_l = np.searchsorted(self._lower, pattern.indptr)
        made = spmatrix_from_csc(n, n, indptr_l, rows_l, complex_values)
        if made is None:  # cvxopt's C API not usable: its triplet constructor
            self._values = None
            self._matrix = cvxopt.spmatrix(0.0, cvxopt.matrix(rows_l.astype(np.int64)),
                                           cvxopt.matrix(cols[self._lower].astype(np.int64)),
                                           (n, n),
                                           "z" if complex_values else "d")
        else:
            self._matrix, self._values = made
        options = self._cholmod.options
        options["supernodal"] = 2 if supernodal else 1
        if ordering is None:
            self._factor = self._cholmod.symbolic(self._matrix, uplo="L")
            return
        options["nmethods"] = 1
        try:
            self._factor = self._cholmod.symbolic(
                self._matrix, p=cvxopt.matrix(np.asarray(ordering, np.int64)), uplo="L")
        finally:
            del options["nmethods"]

    def factorize(self, data: np.ndarray) -> None:
        """Numeric Cholesky with the stored symbolic analysis."""
        if self._n == 0:
            return
        if self._values is None:
            self._matrix.V = self._cvxopt.matrix(data[self._lower])
        else:
            np.take(data, self._lower, out=self._values)
        try:
            self._cholmod.numeric(self._matrix, self._factor)
        except ArithmeticError as exc:
            raise NotPositiveDefiniteError(str(exc)) from None

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """Solve ``A x = rhs`` in place on a cvxopt copy."""
        if self._n == 0:
            return np.zeros_like(rhs, dtype=self._dtype)
        b = self._cvxopt.matrix(np.asfortranarray(rhs, dtype=self._dtype))
        self._cholmod.solve(self._factor, b)
        out = np.array(b, dtype=self._dtype)
        return out.reshape(rhs.shape)

    def lower_factor(self) -> LowerFactor:
        """Return ``L`` and the permutation of ``P A P^T = L L^T``; the factor is used up.

        cvxopt's ``getfactor`` turns the numeric factor into a symbolic one: ``factorize``
        again before the next ``solve``.
        """
        from scipy.sparse import csc_matrix

        b = self._cvxopt.matrix(np.arange(self._n, dtype=float))
        self._cholmod.solve(self._factor, b, sys=7)  # P b: row k holds variable b[k]
        position = np.empty(self._n, np.int64)
        position[np.array(b).reshape(-1).astype(np.int64)] = np.arange(self._n)
        ptr, rows, vals = self._cholmod.getfactor(self._factor).CCS
        low = csc_matrix((np.asarray(vals).reshape(-1), np.asarray(rows).reshape(-1),
                          np.asarray(ptr).reshape(-1)), shape=(self._n, self._n), copy=False)
        low.sort_indices()
        return LowerFactor(low.indptr.astype(np.int64, copy=False),
                           low.indices.astype(np.int64, copy=False), low.data, position)


def cholmod_available() -> bool:
    """Return whether the optional CHOLMOD back-end (cvxopt) can be imported."""
    try:
        import cvxopt.amd  # noqa: F401  (the ordering's AMD, loaded with it)
        import cvxopt.cholmod  # noqa: F401
    except ImportError:
        return False
    return True


def make_linear_solver(name: str = "auto") -> SparseCholesky:
    """Return a solver by name: ``"auto"`` (CHOLMOD when installed), ``"scipy"``, ``"cholmod"``."""
    if name == "scipy":
        return ScipyCholesky()
    if name == "cholmod":
        return CholmodCholesky()
    if name == "auto":
        return CholmodCholesky() if cholmod_available() else ScipyCholesky()
    raise ValueError(f"unknown linear solver {name!r}: expected auto, scipy or cholmod")
