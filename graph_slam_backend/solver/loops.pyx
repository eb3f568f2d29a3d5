# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
# cython: cdivision=True
"""The solver's compiled loops, built by Cython with the package (``setup.py``).

One extension module, one concept per included file (the shared memoryview runtime that
Cython writes into every extension is then compiled once, not three times):

* ``edge_loops.pxi``: edge errors, Jacobians, ``e^T Omega e`` and the SE(3) retraction, one
  loop over the edges (twins of :mod:`~graph_slam_backend.solver.residuals`);
* ``fill_loops.pxi``: the fill of ``H`` and ``b`` through the pattern's index maps and the
  scalar pattern itself (twins of :mod:`~graph_slam_backend.solver.linear_system`);
* ``tree_loops.pxi``: the Bayes tree's symbolic and numeric elimination, fronts factored
  by LAPACK from ``scipy.linalg.cython_lapack`` (twins of
  :mod:`~graph_slam_backend.solver.tree_elimination`);
* ``solve_loops.pxi``: the tree's back-substitution, whole or partial (iSAM2's "wildfire";
  twins of :mod:`~graph_slam_backend.solver.tree_solve`).

The numpy (and plain-Python) functions are the reference and the fallback; which set runs
is decided by :mod:`~graph_slam_backend.solver.kernel_dispatch`.  Arguments are
C-contiguous float64 / int64 arrays (``kernel_floats``, ``kernel_indices``).  No
``fastmath``-like flags: the results agree with the references to rounding.
"""

#: The loops' calling conventions and array layouts; ``kernel_dispatch.LOOPS_INTERFACE``
#: must match (a module built from older sources is not used).  2: the Bayes tree's
#: cached updates as packed lower triangles.
LOOPS_INTERFACE = 2

include "edge_loops.pxi"
include "fill_loops.pxi"
include "tree_loops.pxi"
include "solve_loops.pxi"
