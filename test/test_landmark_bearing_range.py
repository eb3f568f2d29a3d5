"""GTSAM's bearing-range landmark lines (``BR``, ``LANDMARK``, ``VERTEX_XY`` in ``.graph``
files): fields as GTSAM's ``load2D`` reads them, round trip, a point at zero range, and the
chi2 and optimum beside GTSAM itself (its ``load2D`` and Gauss-Newton, when installed)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from graph_slam_backend.geometry import se2
from graph_slam_backend.io.toro_landmarks import format_toro_landmarks, parse_toro_landmarks
from graph_slam_backend.solver.factor_linearization import FactorProblem
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.linearization import Objective
from graph_slam_backend.solver.optimizer import SolverConfig, optimize

HEAD = ("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 1.5707963267948966\n"
        "EDGE2 0 1 1 0 1.5707963267948966 1 0 1 1 0 0\n")


def test_fields_as_gtsam_reads_them() -> None:
    text = HEAD + ("BR 0 7 0.5 2 0.1 0.2\n"
                   "LANDMARK 1 8 3 4 0.5 0 0.5\n"
                   "VERTEX_XY 8 9 9\n")
    graph, report = parse_toro_landmarks(text)
    assert report.unknown_tags == {}
    assert graph.point_ids.tolist() == [7, 8]
    br = graph.bearing_ranges
    np.testing.assert_allclose(br.measurement, [[0.5, 2.0], [np.arctan2(4, 3), 5.0]])
    # LANDMARK: GTSAM's conversion, bearing sigma sqrt(v1 / 10), range sigma sqrt(v1)
    np.testing.assert_allclose(br.information[1], np.diag([10 / 0.5, 1 / 0.5]))
    np.testing.assert_allclose(br.information[0], np.diag([100.0, 25.0]))
    # point 7 starts where its observation from pose 0 puts it; point 8 at its vertex
    np.testing.assert_allclose(graph.points[0], 2 * np.array([np.cos(0.5), np.sin(0.5)]))
    np.testing.assert_array_equal(graph.points[1], [9, 9])


def test_round_trip() -> None:
    graph, _ = parse_toro_landmarks(HEAD + "BR 0 7 0.5 2 0.1 0.2\nBR 1 7 -0.3 1.5 0.1 0.2\n")
    text = format_toro_landmarks(graph)
    again, _ = parse_toro_landmarks(text)
    assert format_toro_landmarks(again) == text
    np.testing.assert_array_equal(again.points, graph.points)


def test_point_at_zero_range_is_reported(caplog: pytest.LogCaptureFixture) -> None:
    graph, _ = parse_toro_landmarks(HEAD + "BR 0 7 0.5 0 0.1 0.2\nBR 1 8 0.1 3 0.1 0.2\n")
    with caplog.at_level(logging.WARNING):
        result = optimize(graph)
    assert result.undetermined_points == 1
    assert np.all(np.isfinite(result.points)) and np.all(np.isfinite(result.poses))


def _simulated_file(tmp_path, noise_free_odometry: bool):  # noqa: ANN001, ANN202
    rng = np.random.default_rng(3)
    n, m = 40, 10
    truth = np.zeros((n, 3))
    for k in range(1, n):
        truth[k] = se2.compose(truth[k - 1], np.array([1.0, 0.0, 0.15]))
    odo = se2.between(truth[:-1], truth[1:])
    if not noise_free_odometry:
        odo = se2.compose(odo, rng.normal(0, [0.05, 0.05, 0.02], (n - 1, 3)))
    landmarks = rng.uniform(-5, 10, (m, 2))
    lines = [f"VERTEX2 {k} {x!r} {y!r} {t!r}" for k, (x, y, t) in enumerate(truth.tolist())]
    lines += [f"EDGE2 {k} {k + 1} {z[0]!r} {z[1]!r} {z[2]!r} 100 0 100 400 0 0"
              for k, z in enumerate(odo.tolist())]
    for k in range(n):
        for j in rng.choice(m, 3, replace=False):
            c, s = np.cos(truth[k, 2]), np.sin(truth[k, 2])
            d = landmarks[j] - truth[k, :2]
            y = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
            b = float(np.arctan2(y[1], y[0]) + rng.normal(0, 0.02))
            r = float(np.hypot(*y) + rng.normal(0, 0.1))
            lines.append(f"BR {k} {j} {b!r} {r!r} 0.02 0.1")
    path = tmp_path / "landmarks.graph"
    path.write_text("\n".join(lines) + "\n")
    return path


def _gtsam_run(path, gtsam):  # noqa: ANN001, ANN202
    graph, initial = gtsam.load2D(str(path), None, 0, False, True,
                                  gtsam.NoiseFormat.NoiseFormatTORO)
    graph.add(gtsam.PriorFactorPose2(0, initial.atPose2(0),
                                     gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    return graph, initial


def test_chi2_of_the_same_estimate_is_gtsams(tmp_path) -> None:  # noqa: ANN001
    gtsam = pytest.importorskip("gtsam", reason="gtsam is not installed")
    path = _simulated_file(tmp_path, noise_free_odometry=True)  # odometry errors are 0
    graph, initial = _gtsam_run(path, gtsam)
    ours, _ = parse_toro_landmarks(path.read_text(), frame="gtsam")
    lin = FactorProblem.build(ours, Objective(ours.poses, RobustKernels(), None)).start()
    assert lin.chi2 == pytest.approx(2 * graph.error(initial), rel=1e-9)


def test_optimum_at_or_below_gtsam_gn(tmp_path) -> None:  # noqa: ANN001
    gtsam = pytest.importorskip("gtsam", reason="gtsam is not installed")
    path = _simulated_file(tmp_path, noise_free_odometry=False)
    graph, initial = _gtsam_run(path, gtsam)
    params = gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(1e-12)
    result = gtsam.GaussNewtonOptimizer(graph, initial, params).optimize()
    ours, _ = parse_toro_landmarks(path.read_text(), frame="gtsam")
    poses = np.array([[result.atPose2(k).x(), result.atPose2(k).y(), result.atPose2(k).theta()]
                      for k in ours.poses.vertex_ids.tolist()])
    points = np.array([result.atPoint2(gtsam.symbol("l", k)) for k in ours.point_ids.tolist()])
    problem = FactorProblem.build(ours, Objective(ours.poses, RobustKernels(), None))
    gtsam_scored = problem.start(poses, points).chi2
    mine = optimize(ours, SolverConfig(relative_tolerance=1e-12))
    assert mine.status == "converged"
    assert mine.chi2_final <= gtsam_scored * (1 + 1e-6)
