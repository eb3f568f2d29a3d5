"""The convergence test that predicts the next decrease with the previous factorization."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.solver.blas_threads import limit_blas_threads
from graph_slam_backend.solver.optimizer import Optimizer, SolverConfig


def _counted(optimizer: Optimizer) -> dict[str, int]:
    """Count the factorizations and solves of an optimizer's Gauss-Newton solver."""
    counts = {"factorize": 0, "solve": 0}
    solver = optimizer._solver
    for name in counts:
        method = getattr(solver, name)

        def counting(*args, _method=method, _name=name):
            counts[_name] += 1
            return _method(*args)

        setattr(solver, name, counting)
    return counts


@pytest.mark.parametrize("scenario", ["manhattan", "helix"])
def test_stops_without_a_confirming_factorization_at_the_optimum(scenario):
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=300, seed=7)).graph
    optimizer = Optimizer(SolverConfig())
    counts = _counted(optimizer)
    result = optimizer.optimize(graph)
    assert result.success and "next step" in result.message
    assert counts["solve"] > counts["factorize"]  # the last step reuses a factorization
    # The optimum, without the rule: no relative tolerance, a fixed number of iterations.
    tight = Optimizer(SolverConfig(relative_tolerance=0.0, step_tolerance=0.0,
                                   max_iterations=result.iterations + 3)).optimize(graph)
    assert result.chi2_final <= tight.chi2_final * (1.0 + 1e-12)
    assert np.allclose(result.poses, tight.poses, atol=1e-7)
    assert result.chi2_history[-1] == result.chi2_final


def test_far_from_the_optimum_the_rule_does_not_fire():
    graph = simulate(SimulationConfig(num_poses=300, seed=8)).graph
    result = Optimizer(SolverConfig(initialization="none", max_iterations=1)).optimize(graph)
    assert result.status == "max_iterations"
    assert result.iterations == 1


def test_limit_blas_threads_caps_numpy_or_says_why_not():
    message = limit_blas_threads(1)
    assert message
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        pytest.skip("threadpoolctl not installed")
    pools = [p for p in threadpool_info() if p["internal_api"] in ("openblas", "mkl")]
    assert pools and all(p["num_threads"] == 1 for p in pools)


def test_limit_blas_threads_without_threadpoolctl_sets_the_variables_before_numpy():
    code = ("import os, sys; sys.modules['threadpoolctl'] = None; "
            "os.environ.pop('OPENBLAS_NUM_THREADS', None); "
            "from graph_slam_backend.solver.blas_threads import limit_blas_threads; "
            "print(limit_blas_threads(1)); print(os.environ['OPENBLAS_NUM_THREADS']); "
            "import numpy; print(limit_blas_threads(1))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[1] == "1"
    assert "numpy already imported" in out[2]


def test_libraries_loaded_after_the_cap_are_capped_too():
    """scipy's own OpenBLAS loads with scipy.linalg, after the CLIs' cap: it must be capped."""
    pytest.importorskip("threadpoolctl")
    code = ("import os, sys\n"
            "for v in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):\n"
            "    os.environ.pop(v, None)\n"
            "import numpy\n"
            "from graph_slam_backend.solver.blas_threads import limit_blas_threads\n"
            "limit_blas_threads(1)\n"
            "import scipy.linalg\n"
            "from threadpoolctl import threadpool_info\n"
            "print([(p['filepath'], p['num_threads']) for p in threadpool_info()\n"
            "       if p['internal_api'] in ('openblas', 'mkl')])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    pools = eval(out)  # noqa: S307 - our own child's repr of a list of tuples
    assert len(pools) >= 1 and all(n == 1 for _, n in pools), pools
