"""Sparse symmetric positive definite solvers with the symbolic analysis done once.

Two back-ends share one interface (:class:`SparseCholesky`): ``analyze`` once per sparsity
pattern, then ``factorize`` and ``solve`` with new values every iteration.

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
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from graph_slam_backend.solver.linear_system import SparsityPattern


class NotPositiveDefiniteError(ArithmeticError):
    """Raised when a factorization finds the matrix singular or indefinite."""


class SparseCholesky:
    """Interface: ``analyze(pattern)`` once, then ``factorize(data)`` and ``solve(rhs)``."""

    name = "abstract"

    def analyze(self, pattern: SparsityPattern) -> None:  # pragma: no cover - interface
        """Compute the ordering and symbolic structure for this pattern."""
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

    def analyze(self, pattern: SparsityPattern) -> None:
        """Compute a minimum-degree ordering once and the index map that applies it."""
        n = pattern.num_vars
        self._n = n
        if n == 0:
            return
        probe = pattern.to_csc(np.arange(1, pattern.nnz + 1, dtype=float))
        # An ordering only needs the structure: factor a diagonally dominant matrix with it.
        structure = sp.csc_matrix((np.ones(pattern.nnz), pattern.indices, pattern.indptr),
                                  shape=(n, n))
        structure = structure + sp.identity(n, format="csc") * (structure.sum(0).max() + 1)
        lu = spla.splu(structure.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
        # perm_c maps new to old columns the other way round from fancy indexing.
        perm = np.argsort(lu.perm_c)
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
        a = sp.csc_matrix((data[self._map], self._indices, self._indptr),
                          shape=(self._n, self._n))
        try:
            self._lu = spla.splu(a, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": True})
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise NotPositiveDefiniteError(str(exc)) from None
        diag_u = self._lu.U.diagonal()
        if not np.all(diag_u > 0.0) or not np.all(np.isfinite(diag_u)):
            raise NotPositiveDefiniteError("matrix is not positive definite")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """Solve ``A x = rhs``."""
        if self._n == 0:
            return np.zeros_like(rhs, dtype=float)
        x = self._lu.solve(np.ascontiguousarray(rhs[self._perm], dtype=float))
        return x[self._inverse_perm]


class CholmodCholesky(SparseCholesky):
    """CHOLMOD through cvxopt: symbolic analysis once, numeric factorization per call."""

    name = "cholmod"

    def __init__(self) -> None:
        import cvxopt  # noqa: F401  (optional, GPL-3.0-or-later)
        import cvxopt.cholmod

        self._cvxopt = cvxopt
        self._cholmod = cvxopt.cholmod

    def analyze(self, pattern: SparsityPattern) -> None:
        """Build the cvxopt matrix once and run CHOLMOD's symbolic analysis (AMD)."""
        cvxopt = self._cvxopt
        n = pattern.num_vars
        self._n = n
        if n == 0:
            return
        cols = np.repeat(np.arange(n), np.diff(pattern.indptr))
        lower = pattern.indices >= cols
        self._lower = lower
        rows_l = pattern.indices[lower].astype(np.int64)
        cols_l = cols[lower].astype(np.int64)
        values = np.arange(1, rows_l.shape[0] + 1, dtype=float)
        self._matrix = cvxopt.spmatrix(cvxopt.matrix(values), cvxopt.matrix(rows_l),
                                       cvxopt.matrix(cols_l), (n, n))
        # cvxopt sorts the triplets column-major; recover where each stored value came from.
        order = np.array(self._matrix.V, dtype=float).reshape(-1).astype(np.int64) - 1
        self._value_order = np.flatnonzero(lower)[order]
        self._cholmod.options["supernodal"] = 2
        self._factor = self._cholmod.symbolic(self._matrix, uplo="L")

    def factorize(self, data: np.ndarray) -> None:
        """Numeric Cholesky with the stored symbolic analysis."""
        if self._n == 0:
            return
        self._matrix.V = self._cvxopt.matrix(np.ascontiguousarray(data[self._value_order]))
        try:
            self._cholmod.numeric(self._matrix, self._factor)
        except ArithmeticError as exc:
            raise NotPositiveDefiniteError(str(exc)) from None

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """Solve ``A x = rhs`` in place on a cvxopt copy."""
        if self._n == 0:
            return np.zeros_like(rhs, dtype=float)
        b = self._cvxopt.matrix(np.asfortranarray(rhs, dtype=float))
        self._cholmod.solve(self._factor, b)
        out = np.array(b, dtype=float)
        return out.reshape(rhs.shape)


def cholmod_available() -> bool:
    """Return whether the optional CHOLMOD back-end (cvxopt) can be imported."""
    try:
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
