"""CHOLMOD's matrix made from CSC arrays (cvxopt's C API), and glibc's malloc thresholds."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.solver import allocator, cvxopt_csc
from graph_slam_backend.solver.linear_solvers import CholmodCholesky, cholmod_available
from graph_slam_backend.solver.linear_system import (
    block_structure,
    edge_blocks,
    expand_pattern,
    fill,
)
from graph_slam_backend.solver.optimizer import gauge_fixed
from graph_slam_backend.solver.ordering import expand_ordering, node_ordering
from graph_slam_backend.solver.residuals import linearize

needs_cvxopt = pytest.mark.skipif(not cholmod_available(), reason="cvxopt not installed")


@pytest.fixture(autouse=True)
def _fresh_check():
    """Let every test (and the tests after these) decide the fast path anew."""
    yield
    cvxopt_csc._state.pop("new", None)


def _system(scenario: str = "helix", num_poses: int = 120):
    graph = simulate(SimulationConfig(scenario=scenario, num_poses=num_poses, seed=3)).graph
    blocks = block_structure(graph.edge_i, graph.edge_j, gauge_fixed(graph))
    pattern = expand_pattern(blocks, graph.tangent_size)
    errors, a, b = linearize(graph)
    h_data, grad = fill(pattern, *edge_blocks(a, b, graph.information, errors))
    return blocks, pattern, h_data, grad


@needs_cvxopt
@pytest.mark.parametrize("complex_values", [False, True])
def test_matrix_from_csc_is_the_triplet_one(complex_values):
    import cvxopt

    rng = np.random.default_rng(0)
    dense = np.tril(rng.random((40, 30)) < 0.2)
    dense[[0, 5], :] = False  # empty rows; column 3 empty below
    dense[:, 3] = False
    rows, cols = np.nonzero(dense.T)[::-1]  # column-major, rows sorted in each column
    indptr = np.concatenate([[0], np.cumsum(dense.sum(0))])
    made = cvxopt_csc.spmatrix_from_csc(40, 30, indptr, rows, complex_values)
    assert made is not None
    matrix, values = made
    assert values.shape == (rows.size,) and not values.any()
    data = rng.random(rows.size) + (1j * rng.random(rows.size) if complex_values else 0.0)
    values[:] = data
    tc = "z" if complex_values else "d"
    reference = cvxopt.spmatrix(cvxopt.matrix(data), cvxopt.matrix(rows), cvxopt.matrix(cols),
                                (40, 30), tc)
    assert matrix.size == (40, 30) and matrix.typecode == tc
    for ours, theirs in zip(matrix.CCS, reference.CCS, strict=True):
        assert np.array_equal(np.asarray(ours), np.asarray(theirs))
    del matrix  # the values keep the matrix alive
    values[0] = 7.0
    assert values.base.matrix.CCS[2][0] == 7.0


@needs_cvxopt
def test_empty_matrix_from_csc():
    matrix, values = cvxopt_csc.spmatrix_from_csc(3, 3, np.zeros(4, np.int64),
                                                  np.zeros(0, np.int64))
    assert matrix.size == (3, 3) and values.size == 0 and len(matrix.V) == 0


@needs_cvxopt
def test_cholmod_with_and_without_the_csc_matrix_agree(monkeypatch):
    blocks, pattern, h_data, grad = _system()
    order = expand_ordering(node_ordering(blocks), 6)
    fast = CholmodCholesky()
    fast.analyze(pattern, order)
    assert fast._values is not None
    fast.factorize(h_data)
    monkeypatch.setitem(cvxopt_csc._state, "new", None)  # as if the C API were unusable
    assert not cvxopt_csc.fast_path_available()
    slow = CholmodCholesky()
    slow.analyze(pattern, order)
    assert slow._values is None
    slow.factorize(h_data)
    for ours, theirs in zip(fast._matrix.CCS, slow._matrix.CCS, strict=True):
        assert np.array_equal(np.asarray(ours), np.asarray(theirs))
    assert np.array_equal(fast.solve(-grad), slow.solve(-grad))
    # New values go into the same matrix: a second factorization sees them.
    fast.factorize(2.0 * h_data)
    assert np.allclose(fast.solve(-grad), 0.5 * slow.solve(-grad), rtol=1e-9, atol=0.0)


def test_a_failing_self_check_turns_the_fast_path_off(monkeypatch):
    monkeypatch.delitem(cvxopt_csc._state, "new", raising=False)
    monkeypatch.setattr(cvxopt_csc, "_self_check", lambda new: False)
    assert cvxopt_csc.spmatrix_from_csc(1, 1, np.array([0, 1]), np.array([0])) is None
    monkeypatch.delitem(cvxopt_csc._state, "new")
    monkeypatch.setattr(cvxopt_csc, "_new_function", lambda: None)
    assert not cvxopt_csc.fast_path_available()


@needs_cvxopt
def test_an_unexpected_object_layout_is_refused_before_any_write(monkeypatch):
    import cvxopt

    monkeypatch.delitem(cvxopt_csc._state, "new", raising=False)
    monkeypatch.setattr(cvxopt_csc, "_new_function",
                        lambda: lambda rows, cols, nnz, tc: cvxopt.matrix(0.0, (rows, cols)))
    assert not cvxopt_csc.fast_path_available()  # not an spmatrix: refused, triplets used
    monkeypatch.undo()
    new = cvxopt_csc._new_function()
    monkeypatch.delitem(cvxopt_csc._state, "new", raising=False)
    monkeypatch.setattr(cvxopt_csc, "_new_function",
                        lambda: lambda rows, cols, nnz, tc: new(rows + 1, cols, nnz, tc))
    assert not cvxopt_csc.fast_path_available()  # sizes read back differ: refused


def test_tune_allocator_sets_glibc_thresholds_once_and_leaves_user_settings():
    script = ("import os, sys; from graph_slam_backend.solver import allocator as a; "
              "print(a.tune_allocator()); print(a.tune_allocator() is a._done[0])")
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": ":".join(sys.path)}
    said = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, check=True).stdout.splitlines()
    if allocator._libc() is not None:
        reserve = {"madvise": ", heap reserve 128 MiB on huge pages"}.get(
            allocator.transparent_huge_pages(), "")
        assert said[0] == f"malloc: mmap threshold 32 MiB, trim threshold 64 MiB{reserve}"
    else:
        assert "left as they are" in said[0]
    assert said[1] == "True"
    user = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=dict(env, MALLOC_TRIM_THRESHOLD_="1000000"), check=True)
    assert user.stdout.splitlines()[0] == "malloc left as set by MALLOC_TRIM_THRESHOLD_"


@pytest.mark.skipif(allocator._libc() is None or allocator.transparent_huge_pages() != "madvise",
                    reason="needs glibc and transparent huge pages in madvise mode")
def test_the_heap_reserve_is_advised_for_huge_pages_and_kept_at_the_top():
    script = textwrap.dedent("""
        import numpy as np
        from graph_slam_backend.solver import allocator as a
        a.tune_allocator()
        # Arrays of 75 MB in all, made and freed: a trim of the heap keeps the reserve.
        blocks = [np.ones(3_100_000) for _ in range(3)]
        del blocks
        flags = {}
        name = None
        for line in open("/proc/self/smaps"):
            head = line.split()
            if "-" in head[0] and len(head) >= 5:
                name = (head[0], head[-1])
            elif head[0] == "VmFlags:" and name[1] == "[heap]":
                lo, hi = (int(x, 16) for x in name[0].split("-"))
                flags[(lo, hi)] = "hg" in head[1:]
        advised = sum(hi - lo for (lo, hi), hg in flags.items() if hg)
        print(advised >= a.HEAP_RESERVE - 2 * a.HUGE_PAGE)
    """)
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": ":".join(sys.path)}
    said = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, check=True).stdout.split()
    assert said == ["True"]
