"""What a process that runs the solver does first: BLAS threads capped, kernels loading.

The command-line tools and the node call :func:`prepare_solver_process` at start-up: the
solver's BLAS calls are small, so a second OpenBLAS thread only spins
(:mod:`~graph_slam_backend.solver.blas_threads`), and the compiled kernels, when they are
installed, load in the background while the process sets itself up
(:mod:`~graph_slam_backend.solver.kernel_dispatch`).
"""

from __future__ import annotations

from graph_slam_backend.solver.blas_threads import limit_blas_threads
from graph_slam_backend.solver.kernel_dispatch import prepare_kernels

__all__ = ["prepare_solver_process"]


def prepare_solver_process() -> str:
    """Cap the BLAS pools at one thread and start loading the kernels; say what was done."""
    done = limit_blas_threads(1)
    prepare_kernels()
    return done
