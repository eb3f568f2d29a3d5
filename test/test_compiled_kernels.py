"""The optional compiled (numba) kernels: same results as numpy, and numpy without numba.

The numba tests are skipped, with a message, when numba is not importable; the tests of
the fallback (numba blocked with ``sys.modules['numba'] = None`` in a subprocess) always run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, add_wrong_closures, simulate
from graph_slam_backend.solver import kernel_cache, kernel_dispatch, linear_system, residuals
from graph_slam_backend.solver.kernels import RobustKernel, RobustKernels
from graph_slam_backend.solver.optimizer import SolverConfig, optimize

REPO = Path(__file__).resolve().parent.parent
NUMBA_MISSING = "numba is not installed (optional accelerator): the compiled path is not tested"


def _graph(dim: int, num_poses: int = 150, seed: int = 2):
    scenario = "manhattan" if dim == 2 else "helix"
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=num_poses, seed=seed)).graph
    rng = np.random.default_rng(seed)  # a poor estimate, so that errors and steps are large
    graph.poses[:, :3] += rng.normal(0.0, 0.3, (graph.num_poses, 3))
    if dim == 3:
        q = graph.poses[:, 3:] + rng.normal(0.0, 0.05, (graph.num_poses, 4))
        graph.poses[:, 3:] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return graph


def _both(fn):  # noqa: ANN001, ANN202 - any callable
    """Return ``fn()`` with the numpy kernels and with the compiled ones."""
    with kernel_dispatch.using_kernels("numpy") as active:
        assert active == "numpy"
        reference = fn()
    with kernel_dispatch.using_kernels("numba") as active:
        assert active == "numba", kernel_dispatch.kernel_status()
        fast = fn()
    return reference, fast


def _close(x, y, rtol=1e-12):  # noqa: ANN001, ANN202
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape and x.dtype == y.dtype
    scale = max(float(np.max(np.abs(x), initial=0.0)), 1e-300)
    assert float(np.max(np.abs(x - y), initial=0.0)) <= rtol * scale


@pytest.mark.parametrize("dim", [2, 3])
def test_every_kernel_matches_numpy(dim):
    pytest.importorskip("numba", reason=NUMBA_MISSING)
    graph = _graph(dim)
    rng = np.random.default_rng(5)
    weights = rng.uniform(0.1, 1.0, graph.num_edges)
    fixed = np.zeros(graph.num_poses, bool)
    fixed[[0, 7]] = True
    blocks = linear_system.block_structure(graph.edge_i, graph.edge_j, fixed)
    delta = rng.normal(0.0, 0.1, (graph.num_poses, graph.tangent_size))

    def run():  # noqa: ANN202
        pattern = linear_system.expand_pattern(blocks, graph.tangent_size)
        errors, a, b = residuals.linearize(graph)
        omega = linear_system.weighted_information(graph.information, weights)
        h_blocks = linear_system.hessian_blocks(a, b, omega)
        g_blocks = linear_system.gradient_blocks(a, b, omega, errors)
        return dict(
            pattern=pattern, errors=errors, a=a, b=b, h_blocks=h_blocks, g_blocks=g_blocks,
            only_errors=residuals.edge_errors(graph),
            squares=residuals.weighted_squares(errors, graph.information),
            retracted=residuals.retract(dim, graph.poses, delta),
            fill=linear_system.fill(pattern, h_blocks, g_blocks),
            h=linear_system.hessian_values(pattern, a, b, graph.information, weights),
            g=linear_system.gradient_values(pattern, a, b, graph.information, errors, weights),
            h_plain=linear_system.hessian_values(pattern, a, b, graph.information))

    ref, fast = _both(run)
    for field in dataclasses.fields(ref["pattern"]):  # integer maps: identical
        x, y = getattr(ref["pattern"], field.name), getattr(fast["pattern"], field.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), field.name
        else:
            assert x == y, field.name
    for name in ("errors", "a", "b", "h_blocks", "g_blocks", "only_errors", "squares",
                 "retracted", "h", "g", "h_plain"):
        _close(ref[name], fast[name])
    for x, y in zip(ref["fill"], fast["fill"], strict=True):
        _close(x, y)
    # The fused values are the blocks summed: the same as fill(hessian_blocks(...)).
    _close(fast["h"], fast["fill"][0])
    _close(fast["g"], fast["fill"][1])


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("robust", [False, True])
def test_optimize_gives_the_same_result_with_both_kernels(dim, robust):
    pytest.importorskip("numba", reason=NUMBA_MISSING)
    graph = _graph(dim, num_poses=200, seed=3)
    config = SolverConfig()
    if robust:
        graph, _ = add_wrong_closures(graph, 0.1, seed=1)
        config = SolverConfig(kernels=RobustKernels(loop_closure=RobustKernel("dcs", 1.0)))
    ref, fast = _both(lambda: optimize(graph, config))
    assert ref.status == fast.status == "converged"
    assert ref.iterations == fast.iterations
    assert abs(ref.chi2_final - fast.chi2_final) <= 1e-12 * ref.chi2_final
    assert np.max(np.abs(ref.poses - fast.poses)) <= 1e-10
    assert fast.initialization == ref.initialization


def test_kernels_compile_once_per_entry_point():
    """Every call above passed the types the warm-up compiled: no second specialization."""
    pytest.importorskip("numba", reason=NUMBA_MISSING)
    from graph_slam_backend.solver import compiled_kernels

    with kernel_dispatch.using_kernels("numba"):
        for dim in (2, 3):
            optimize(_graph(dim, num_poses=40), SolverConfig())
    for fn in compiled_kernels.KERNELS:
        assert len(fn.signatures) == 1, (fn.py_func.__name__, fn.signatures)


def _run(code: str, **env: str) -> dict:
    environment = {k: v for k, v in os.environ.items() if k != kernel_dispatch.ENV_VARIABLE}
    environment.update(env)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=REPO, env=environment, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


OPTIMIZE_WITHOUT_NUMBA = """
import json, logging, sys
sys.modules["numba"] = None  # numba blocked: every import of it fails
logging.basicConfig(level=logging.WARNING)
import graph_slam_backend.solver.compiled_kernels as ck
from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.solver import kernel_dispatch
from graph_slam_backend.solver.optimizer import optimize
out = {"available": ck.AVAILABLE}
for scenario in ("manhattan", "helix"):
    result = optimize(simulate(SimulationConfig(scenario=scenario, num_poses=80, seed=1)).graph)
    out[scenario] = [result.status, result.chi2_final]
out["status"] = kernel_dispatch.kernel_status()
print(json.dumps(out))
"""


@pytest.mark.parametrize("mode", ["auto", "numba"])
def test_the_package_optimizes_with_numba_blocked(mode):
    out = _run(OPTIMIZE_WITHOUT_NUMBA, GRAPH_SLAM_BACKEND_KERNELS=mode)
    assert out["available"] is False
    assert out["status"]["active"] == "numpy"
    for scenario in ("manhattan", "helix"):
        status, chi2 = out[scenario]
        assert status == "converged" and np.isfinite(chi2)


STATUS = """
import json
from graph_slam_backend.solver import kernel_dispatch
print(json.dumps(kernel_dispatch.kernel_status()))
"""


def test_numpy_mode_is_honoured():
    assert _run(STATUS, GRAPH_SLAM_BACKEND_KERNELS="numpy")["active"] == "numpy"


def test_auto_with_a_cold_cache_keeps_numpy_for_the_process(tmp_path):
    """A cold cache is not compiled in the foreground: numpy, the same for the whole run."""
    pytest.importorskip("numba", reason=NUMBA_MISSING)
    out = _run(STATUS, GRAPH_SLAM_BACKEND_KERNELS="auto", NUMBA_CACHE_DIR=str(tmp_path))
    assert out["active"] == "numpy" and "cold" in out["reason"], out


def test_auto_uses_a_warm_cache():
    pytest.importorskip("numba", reason=NUMBA_MISSING)
    if not kernel_cache.cache_is_warm():
        pytest.skip("the kernel cache is cold here (run make, or "
                    "python -m graph_slam_backend.solver.compiled_kernels --warm)")
    out = _run(STATUS, GRAPH_SLAM_BACKEND_KERNELS="auto")
    assert out["active"] == "numba", out


def test_cache_goes_to_a_user_directory_when_the_package_is_read_only(tmp_path, monkeypatch):
    in_tree = kernel_cache.KERNEL_SOURCE.parent / "__pycache__"
    real_writable = kernel_cache._writable
    monkeypatch.setattr(kernel_cache, "_writable",
                        lambda path: path != in_tree and real_writable(path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    location = kernel_cache.cache_location()
    assert location.origin == "user"
    assert location.directory == tmp_path / "graph_slam_backend" / "numba"
    assert location.numba_cache_dir == str(location.directory)
    monkeypatch.setattr(kernel_cache, "_writable", lambda path: False)
    nowhere = kernel_cache.cache_location()
    assert nowhere.directory is None and not kernel_cache.cache_is_warm(nowhere)
    assert not kernel_cache.write_warm_stamp(nowhere)


def test_warm_stamp_records_source_and_versions(tmp_path, monkeypatch):
    location = kernel_cache.CacheLocation(tmp_path, str(tmp_path), "user")
    monkeypatch.setattr(kernel_cache, "build_identity",
                        lambda: {"source_sha256": "abc", "numba": "1", "llvmlite": "2",
                                 "python": "3"})
    assert not kernel_cache.cache_is_warm(location)
    assert kernel_cache.write_warm_stamp(location)
    assert kernel_cache.cache_is_warm(location)
    monkeypatch.setattr(kernel_cache, "build_identity",
                        lambda: {"source_sha256": "changed", "numba": "1", "llvmlite": "2",
                                 "python": "3"})
    assert not kernel_cache.cache_is_warm(location)  # edited kernels: the stamp is stale


def test_unknown_mode_is_refused_by_select_and_ignored_in_the_environment(monkeypatch):
    with pytest.raises(ValueError, match="kernel mode"):
        kernel_dispatch.select_kernels("fortran")
    monkeypatch.setenv(kernel_dispatch.ENV_VARIABLE, "fortran")
    assert kernel_dispatch.requested_mode() == "auto"
