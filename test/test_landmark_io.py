"""g2o point and prior tags: field order, round trip, missing vertices, bad input, the CLI,
and GTSAM's landmark files (skipped clearly without ``../shared/datasets``).

Field order is checked twice: against hand-written lines (each number lands where g2o's
``read()`` puts it) and, when g2opy is installed, by g2o itself: g2o loads what we write and
its chi2 of that estimate equals ours.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from factor_graphs import make_graph

from graph_slam_backend.io.g2o import G2oParseError, G2oReport
from graph_slam_backend.io.g2o_factors import (
    format_factor_graph,
    parse_factor_graph,
    read_factor_graph,
    write_factor_graph,
)
from graph_slam_backend.optimize import main
from graph_slam_backend.solver.factor_linearization import FactorProblem
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.linearization import Objective
from graph_slam_backend.solver.optimizer import optimize

TEXT_2D = """VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1 0 0.1
VERTEX_XY 5 2 3
EDGE_SE2 0 1 1 0 0.1 10 1 2 20 3 30
EDGE_SE2_XY 1 5 1.5 2.5 4 0.5 6
LANDMARK2 0 7 2 -1 10 0 10
EDGE_PRIOR_SE2 0 0.1 0.2 0.3 1 0 0 2 0 3
EDGE_PRIOR_SE2_XY 1 1.1 0.1 7 0 8
"""

TEXT_3D = """VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1
VERTEX_SE3:QUAT 1 1 0 0 0 0 0.1 0.99498743710662
VERTEX_TRACKXYZ 9 1 2 3
PARAMS_SE3OFFSET 4 0.1 0.2 0.3 0 0 0 2
EDGE_SE3:QUAT 0 1 1 0 0 0 0 0.1 0.99498743710662 """ + " ".join(
    str(v) for v in np.eye(6)[np.triu_indices(6)]) + """
EDGE_SE3_TRACKXYZ 1 9 4 0.5 1.5 2.5 1 0.1 0.2 2 0.3 3
EDGE_SE3_PRIOR 0 4 0.1 0.2 0.3 0 0 0 1 """ + " ".join(
    str(v) for v in 2 * np.eye(6)[np.triu_indices(6)]) + """
EDGE_SE3_XYZ_PRIOR 1 4 1 0.1 0.2 5 0 0 6 0 7
"""


def test_2d_fields_land_where_g2o_reads_them() -> None:
    graph, report = parse_factor_graph(TEXT_2D)
    assert report.unknown_tags == {}
    assert graph.point_ids.tolist() == [5, 7]
    np.testing.assert_array_equal(graph.points[0], [2, 3])
    obs = graph.observations
    np.testing.assert_array_equal(obs.pose, [1, 0])
    np.testing.assert_array_equal(obs.measurement, [[1.5, 2.5], [2, -1]])
    np.testing.assert_array_equal(obs.information[0], [[4, 0.5], [0.5, 6]])
    # point 7 has no vertex line: it starts where its observation from pose 0 puts it
    np.testing.assert_allclose(graph.points[1], [2, -1])
    pp, xp = graph.pose_priors, graph.position_priors
    np.testing.assert_array_equal(pp.measurement, [[0.1, 0.2, 0.3]])
    np.testing.assert_array_equal(pp.information[0], np.diag([1.0, 2, 3]))
    np.testing.assert_array_equal(xp.pose, [1])
    np.testing.assert_array_equal(xp.information[0], np.diag([7.0, 8]))


def test_3d_fields_land_where_g2o_reads_them() -> None:
    graph, _ = parse_factor_graph(TEXT_3D)
    obs = graph.observations
    np.testing.assert_array_equal(obs.param_id, [4])
    np.testing.assert_allclose(obs.offset[0], [0.1, 0.2, 0.3, 0, 0, 0, 1])  # normalized
    np.testing.assert_array_equal(obs.measurement, [[0.5, 1.5, 2.5]])
    np.testing.assert_array_equal(obs.information[0],
                                  [[1, 0.1, 0.2], [0.1, 2, 0.3], [0.2, 0.3, 3]])
    np.testing.assert_array_equal(graph.pose_priors.information[0], 2 * np.eye(6))
    np.testing.assert_array_equal(graph.position_priors.param_id, [4])
    np.testing.assert_array_equal(graph.position_priors.information[0],
                                  [[5, 0, 0], [0, 6, 0], [0, 0, 7]])


@pytest.mark.parametrize("text", [TEXT_2D, TEXT_3D])
def test_round_trip_is_exact(text: str) -> None:
    graph, _ = parse_factor_graph(text)
    written = format_factor_graph(graph)
    again, _ = parse_factor_graph(written)
    assert format_factor_graph(again) == written
    np.testing.assert_array_equal(again.points, graph.points)
    np.testing.assert_array_equal(again.poses.poses, graph.poses.poses)


def test_missing_pose_vertices_start_from_the_odometry() -> None:
    text = ("EDGE_SE2 3 4 1 0 1.5707963267948966 1 0 0 1 0 1\n"
            "EDGE_SE2 4 5 2 0 0 1 0 0 1 0 1\n"
            "LANDMARK2 5 3 1 0 1 0 1\n")
    graph, _ = parse_factor_graph(text)
    np.testing.assert_allclose(graph.poses.poses, [[0, 0, 0], [1, 0, np.pi / 2],
                                                   [1, 2, np.pi / 2]], atol=1e-15)
    np.testing.assert_allclose(graph.points, [[1, 3]], atol=1e-15)


@pytest.mark.parametrize("line, message", [
    ("EDGE_SE2_XY 9 5 1 1 1 0 1", "unknown pose 9"),
    ("EDGE_PRIOR_SE2_XY 0 1 1 -1 0 1", "not positive semi-definite"),
    ("EDGE_SE2_XY 0 5 1 1 1 0", "EDGE_SE2_XY"),
])
def test_bad_lines_name_their_line(line: str, message: str) -> None:
    text = "VERTEX_SE2 0 0 0 0\nVERTEX_XY 5 1 1\n" + line + "\n"
    with pytest.raises(G2oParseError, match=message) as info:
        parse_factor_graph(text)
    assert "line 3" in str(info.value)


def test_unknown_offset_parameter_is_an_error() -> None:
    text = TEXT_3D.replace("EDGE_SE3_TRACKXYZ 1 9 4", "EDGE_SE3_TRACKXYZ 1 9 8")
    with pytest.raises(G2oParseError, match="PARAMS_SE3OFFSET 8"):
        parse_factor_graph(text)


@pytest.mark.parametrize("dim", [2, 3])
def test_g2o_reads_what_we_write_with_the_same_chi2(dim: int, tmp_path) -> None:  # noqa: ANN001
    g2opy = pytest.importorskip("g2opy", reason="g2opy (bench/requirements.txt) not installed")
    graph = make_graph(dim, seed=5)
    if dim == 3:  # g2o needs the offsets as parameters: one per distinct row
        graph.offsets = {}
        for field in (graph.observations, graph.pose_priors):
            ids = np.arange(field.count) + len(graph.offsets)
            graph.offsets.update(zip(ids.tolist(), field.offset, strict=True))
            field.param_id = ids
        graph.position_priors.param_id[:] = 0
    path = tmp_path / "graph.g2o"
    write_factor_graph(graph, path)
    opt = g2opy.SparseOptimizer()
    opt.set_algorithm(g2opy.OptimizationAlgorithmGaussNewton(
        g2opy.BlockSolverX(g2opy.LinearSolverEigenX())))
    assert opt.load(str(path))
    assert len(opt.vertices()) == graph.poses.num_poses + graph.num_points
    assert len(opt.edges()) == graph.num_factors
    opt.initialize_optimization()
    opt.compute_active_errors()
    ours = FactorProblem.build(graph, Objective(graph.poses, RobustKernels(), None)).start()
    assert opt.chi2() == pytest.approx(ours.chi2, rel=1e-12)


def test_cli_optimizes_and_writes_a_factor_graph(tmp_path, capsys) -> None:  # noqa: ANN001
    src, out = tmp_path / "in.g2o", tmp_path / "out.g2o"
    write_factor_graph(make_graph(2, seed=6), src)
    assert main([str(src), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["points"] == 8 and summary["status"] == "converged"
    assert summary["factors"]["observations"] == 48
    written = read_factor_graph(out)
    assert optimize(written).chi2_initial == pytest.approx(summary["chi2_final"], rel=1e-12)
    assert main([str(src), "-o", str(tmp_path / "out.graph")]) == 2
    assert "a TORO output holds poses, landmarks" in capsys.readouterr().err


#: g2o GN's final chi2 (g2opy 2.3.0, Gauss-Newton, BlockSolverX with Eigen's sparse LLT,
#: the first pose fixed, gain threshold 1e-6) on the file this reader makes of each one
#: (``bench/bench_landmarks.py`` runs it; bench/README.md has the table).
G2O_GN_CHI2 = {"cityTrees_reduced_1k.g2o": 44.77485081786394,
               "victoriaPark_reduced_1k.g2o": 80.1947855426182,
               "edge_se3_trackxyz_example.g2o": 0.0}
COUNTS = {"cityTrees_reduced_1k.g2o": (1000, 66, 999, 406),
          "victoriaPark_reduced_1k.g2o": (1000, 48, 999, 606),
          "edge_se3_trackxyz_example.g2o": (1, 1, 0, 1)}


@pytest.mark.parametrize("name", sorted(G2O_GN_CHI2))
def test_gtsam_landmark_files_reach_g2o_gn(name: str, shared_datasets) -> None:  # noqa: ANN001
    path = shared_datasets / "landmarks" / name
    if not path.is_file():
        pytest.skip(f"{path} not found (the copies of GTSAM's examples/Data landmark files)")
    report = G2oReport()
    graph = read_factor_graph(path, report)
    assert report.unknown_tags == {}
    counts = (graph.poses.num_poses, graph.num_points, graph.poses.num_edges,
              graph.observations.count)
    assert counts == COUNTS[name]
    result = optimize(graph)
    assert result.status == "converged", result.message
    assert result.chi2_final <= G2O_GN_CHI2[name] * (1 + 1e-6) + 1e-12
