"""The partial Cholesky of a clique's front (LAPACK in place) against a dense reference.

With numba the routines are scipy's LAPACK and BLAS bound by name; without it
(``sys.modules['numba'] = None`` in a subprocess) the same factorization runs through
``scipy.linalg``.  Both must give ``L11``, ``L21`` and the lower triangle of
``U = F22 - L21 L21^T``, read from the lower triangle alone, and say when ``F11`` is not
positive definite.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from graph_slam_backend.solver.front_lapack import partial_cholesky

REPO = Path(__file__).resolve().parent.parent


def _front(f: int, s: int, seed: int) -> np.ndarray:
    """Return a positive definite ``(f+s)^2`` front with junk above the diagonal."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(f + s, f + s + 3))
    full = a @ a.T
    return np.tril(full) + np.triu(rng.normal(size=full.shape), 1), full


def _reference(full: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    l11 = np.linalg.cholesky(full[:f, :f])
    l21 = np.linalg.solve(l11, full[:f, f:]).T
    return l11, l21, full[f:, f:] - l21 @ l21.T


@pytest.mark.parametrize(("f", "s"), [(3, 0), (6, 9), (18, 40), (1, 5)])
def test_partial_cholesky_matches_the_dense_factorization(f: int, s: int) -> None:
    junk, full = _front(f, s, seed=f + s)
    buf = junk.reshape(-1).copy()
    assert partial_cholesky(buf, f, s) == 0
    out = buf.reshape(f + s, f + s)
    l11, l21, update = _reference(full, f)
    np.testing.assert_allclose(np.tril(out[:f, :f]), l11, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(out[f:, :f], l21, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.tril(out[f:, f:]), np.tril(update), rtol=1e-9, atol=1e-9)
    # the upper triangle is neither read nor written
    np.testing.assert_array_equal(np.triu(out, 1), np.triu(junk, 1))


def test_partial_cholesky_reports_a_front_that_is_not_positive_definite() -> None:
    junk, full = _front(6, 6, seed=1)
    junk[2, 2] = -1.0
    assert partial_cholesky(junk.reshape(-1).copy(), 6, 6) != 0


WITHOUT_NUMBA = """
import json, sys
sys.modules["numba"] = None  # numba blocked: every import of it fails
import numpy as np
from graph_slam_backend.solver import front_lapack
from graph_slam_backend.solver.jit import AVAILABLE
front = np.array(json.loads(sys.argv[1]))
buf = front.reshape(-1).copy()
bad = front.copy(); bad[0, 0] = -1.0
print(json.dumps({"available": AVAILABLE, "info": int(front_lapack.partial_cholesky(buf, 5, 7)),
                  "bad": int(front_lapack.partial_cholesky(bad.reshape(-1), 5, 7)),
                  "out": buf.tolist()}))
"""


def test_without_numba_the_scipy_factorization_gives_the_same_front() -> None:
    junk, _ = _front(5, 7, seed=4)
    environment = dict(os.environ)
    done = subprocess.run([sys.executable, "-c", WITHOUT_NUMBA, json.dumps(junk.tolist())],
                          capture_output=True, text=True, cwd=REPO, env=environment,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["available"] is False and out["info"] == 0 and out["bad"] != 0
    here = junk.reshape(-1).copy()
    assert partial_cholesky(here, 5, 7) == 0
    np.testing.assert_allclose(np.asarray(out["out"]), here, rtol=1e-10, atol=1e-10)


SMOOTHER_WITHOUT_NUMBA = """
import json, sys
sys.modules["numba"] = None
import numpy as np
from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.solver.incremental import IncrementalSmoother
from graph_slam_backend.solver.jit import AVAILABLE
from graph_slam_backend.solver.optimizer import SolverConfig, optimize
from graph_slam_backend.solver.residuals import chi2
assert not AVAILABLE
graph = simulate(SimulationConfig(scenario="manhattan", num_poses=60, seed=2)).graph
sm = IncrementalSmoother(2)
sm.add_poses(graph.poses, np.arange(graph.num_poses) == 0)  # the first fixed, as in batch
sm.add_edges(graph.edge_i, graph.edge_j, graph.measurements, graph.information,
             graph.edge_kind)
sm.update()
sm.refine(relative_tolerance=1e-12)
batch = optimize(graph, SolverConfig(relative_tolerance=1e-12))
print(json.dumps({"ours": chi2(graph, sm.estimate()), "batch": batch.chi2_final}))
"""


def test_the_smoother_reaches_the_batch_optimum_without_numba() -> None:
    done = subprocess.run([sys.executable, "-c", SMOOTHER_WITHOUT_NUMBA], capture_output=True,
                          text=True, cwd=REPO, env=dict(os.environ), timeout=300)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert abs(out["ours"] - out["batch"]) <= 1e-6 * out["batch"], out
