"""What a process that runs the solver does first: BLAS threads capped, kernels chosen.

The command-line tools and the node call :func:`prepare_solver_process` at start-up: the
solver's BLAS calls are small, so a second OpenBLAS thread only spins
(:mod:`~graph_slam_backend.solver.blas_threads`), and the choice of kernels (the compiled
loops built with the package, or numpy) is made and logged once, before the first use
(:mod:`~graph_slam_backend.solver.kernel_dispatch`).
"""

from __future__ import annotations

from graph_slam_backend.solver.blas_threads import limit_blas_threads
from graph_slam_backend.solver.kernel_dispatch import kernel_status

__all__ = ["prepare_solver_process"]


def prepare_solver_process() -> str:
    """Cap the BLAS pools at one thread and choose the kernels; say what was done."""
    done = limit_blas_threads(1)
    status = kernel_status()
    return f"{done}; solver kernels: {status['active']} ({status['reason']})"
