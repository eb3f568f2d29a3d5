"""The optimize command line (in-process and as python -m)."""

import json
import subprocess
import sys

import numpy as np

from graph_slam_backend.g2o_io import read_g2o, write_g2o
from graph_slam_backend.optimize import main
from graph_slam_backend.residuals import chi2
from graph_slam_backend.simulation import SimulationConfig, simulate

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
