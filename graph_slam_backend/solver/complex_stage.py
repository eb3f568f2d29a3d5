"""Planar linear least squares in complex form: one complex unknown per pose, ``d = 1``.

In 2D both chordal stages are ``min sum_k w_k |u_j - z_k u_i + c_k|^2`` over complex
``u`` when the translation information of every edge is isotropic (``s I``): the rotation
stage with ``u = cos theta + i sin theta`` and ``z = exp(i theta_z)``, ``c = 0``; the
translation stage with ``u = x + i y``, ``z = 1`` and ``c = -exp(i theta_i) t_z`` (a
rotation does not change an isotropic weight). Its normal equations are Hermitian over the
``N`` poses themselves, the pose graph's own pattern:

* ``H_ii += w |z|^2``, ``H_ij += -w conj(z)``, ``H_ji += -w z``, ``H_jj += w``;
* ``b_i = -w conj(z) e``, ``b_j = w e`` with ``e = u_j - z u_i + c`` at the known values.

This is the real ``d = 2`` system exactly (a complex number ``p + i q`` acts as the block
``[[p, -q], [q, p]]``), so the solution is the same to rounding; but one complex
factorization of the ``N x N`` matrix does about half the work of a real one of the
``2N x 2N`` one, and its symbolic analysis is one of a pattern four times smaller. One
analysis serves both stages.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.solver.linear_solvers import SparseCholesky
from graph_slam_backend.solver.linear_system import (
    BlockStructure,
    expand_pattern,
    fill_gradient,
    fill_hessian,
)


def _complex_fill(fill, pattern, values: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Scatter complex values with a real fill: real and imaginary parts apart."""
    return fill(pattern, np.ascontiguousarray(values.real)) + 1j * fill(
        pattern, np.ascontiguousarray(values.imag))


class ComplexStage:
    """The pose graph's ``N x N`` pattern, analyzed once for complex Hermitian values.

    Parameters
    ----------
    edge_i, edge_j : np.ndarray
        Pose indices of every edge.
    fixed : np.ndarray
        Which poses are held fixed (their ``u`` is known).
    solver : SparseCholesky
        Analyzed here for complex values; used by this stage only.
    blocks : BlockStructure
        The graph's block structure.
    order : np.ndarray
        The fill-reducing order of the free poses (:func:`~.ordering.node_ordering`).

    """

    def __init__(self, edge_i: np.ndarray, edge_j: np.ndarray, fixed: np.ndarray,
                 solver: SparseCholesky, blocks: BlockStructure, order: np.ndarray) -> None:
        self.edge_i, self.edge_j, self.fixed, self.solver = edge_i, edge_j, fixed, solver
        self.pattern = expand_pattern(blocks, 1)
        solver.analyze(self.pattern, order, complex_values=True)

    def solve(self, z: np.ndarray, weight: np.ndarray, known: np.ndarray,
              offset: np.ndarray | None = None) -> np.ndarray:
        """Return ``u`` minimizing ``sum w |u_j - z u_i + c|^2`` with the fixed rows known.

        Parameters
        ----------
        z : np.ndarray
            Complex coefficient per edge, ``(M,)``.
        weight : np.ndarray
            Non-negative weight per edge, ``(M,)``.
        known : np.ndarray
            Complex ``(N,)``; its rows for fixed poses are their values.
        offset : np.ndarray, optional
            ``c``, complex ``(M,)``.

        Returns
        -------
        np.ndarray
            The completed complex ``u``, ``(N,)``.

        """
        u0 = np.where(self.fixed, known, 0.0)
        e0 = u0[self.edge_j] - z * u0[self.edge_i]
        if offset is not None:
            e0 = e0 + offset
        w_zc = weight * np.conj(z)
        h_blocks = np.stack([weight * (z.real * z.real + z.imag * z.imag), -w_zc,
                             -weight * z, weight.astype(complex)], 1)
        g_blocks = np.stack([-w_zc * e0, weight * e0], 1)
        self.solver.factorize(_complex_fill(fill_hessian, self.pattern, h_blocks))
        step = self.solver.solve(-_complex_fill(fill_gradient, self.pattern, g_blocks))
        out = u0.astype(complex)
        out[self.pattern.slot >= 0] += step
        return out
