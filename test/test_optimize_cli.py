"""The optimize command line (in-process and as python -m)."""

import json
import subprocess
import sys

import numpy as np

from graph_slam_backend.eval.simulation import SimulationConfig, simulate
from graph_slam_backend.io.g2o import read_g2o, write_g2o
from graph_slam_backend.solver.residuals import chi2
from graph_slam_backend.tools.optimize import main

KEYS = {"vertices", "edges", "iterations", "chi2_initial", "chi2_final", "time_s", "status"}


def test_json_summary_and_output_file(tmp_path, capsys):
    graph = simulate(SimulationConfig(num_poses=80)).graph
    src, out = tmp_path / "in.g2o", tmp_path / "out.g2o"
    write_g2o(graph, src)
    assert main([str(src), "-o", str(out), "--json", "--algorithm", "gn"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert KEYS <= summary.keys()
    assert summary["vertices"] == 80 and summary["status"] == "converged"
    optimized = read_g2o(out)
    assert np.isclose(chi2(optimized), summary["chi2_final"], rtol=1e-9)
    assert summary["chi2_final"] < summary["chi2_initial"]


def test_bad_input_exit_code(tmp_path, capsys):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0\n")
    assert main([str(bad)]) == 2
    assert "line 1" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.g2o")]) == 2


def test_module_entry_point(tmp_path):
    graph = simulate(SimulationConfig(scenario="helix", num_poses=30)).graph
    src = tmp_path / "in.g2o"
    write_g2o(graph, src)
    done = subprocess.run([sys.executable, "-m", "graph_slam_backend.optimize", str(src), "--json"],
                          capture_output=True, text=True, check=True)
    assert KEYS <= json.loads(done.stdout).keys()


def test_robust_kernel_options(tmp_path, capsys):
    from graph_slam_backend.eval.simulation import add_wrong_closures

    clean = simulate(SimulationConfig(num_poses=200))
    graph, _ = add_wrong_closures(clean.graph, 0.2, 1)
    src = tmp_path / "in.g2o"
    write_g2o(graph, src)
    errors = {}
    for option in (["--loop-kernel", "none"], ["--robust"]):
        out = str(tmp_path / "o.g2o")
        assert main([str(src), *option, "--json", "-o", out]) == 0
        assert json.loads(capsys.readouterr().out)["status"] == "converged"
        poses = read_g2o(tmp_path / "o.g2o").poses
        errors[option[-1]] = np.abs(poses[:, :2] - clean.ground_truth[:, :2]).max()
    assert errors["--robust"] < 0.5 < errors["none"]
    assert main([str(src), "--loop-kernel", "cauchy:2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "converged"
    try:
        main([str(src), "--loop-kernel", "tukey"])
    except SystemExit as exc:
        assert exc.code == 2
    else:
        raise AssertionError("an unknown kernel must be refused")


def test_huge_vertex_id_and_edges_without_vertices_exit_2_with_one_line(tmp_path):
    cases = {
        "huge.g2o": ("VERTEX_SE2 9223372036854775808 0 0 0\n", "larger than"),
        "edges.g2o": ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n", "unknown vertex 0"),
    }
    for name, (text, words) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        run = subprocess.run([sys.executable, "-m", "graph_slam_backend.optimize", str(path)],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 2, run.stderr
        assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr
        assert "line 1" in run.stderr and words in run.stderr


def test_a_batch_optimize_with_cholmod_imports_no_scipy(tmp_path):
    """scipy (0.1-0.3 s of imports) is loaded only where SuperLU, the tree or --robust run."""
    import pytest

    from graph_slam_backend.solver.linear_solvers import cholmod_available

    if not cholmod_available():
        pytest.skip("without cvxopt the batch solver is scipy's SuperLU")
    for scenario in ("manhattan", "helix"):
        src = tmp_path / f"{scenario}.g2o"
        write_g2o(simulate(SimulationConfig(scenario=scenario, num_poses=60)).graph, src)
        code = ("import sys\n"
                "from graph_slam_backend.tools.optimize import main\n"
                f"assert main([{str(src)!r}, '--json', '-o', {str(tmp_path / 'out.g2o')!r}]) == 0\n"
                "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))\n")
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              check=True)
        assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout
