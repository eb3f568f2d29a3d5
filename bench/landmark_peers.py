"""Peers on factor graphs with points (landmarks): g2o GN and GTSAM GN on the same problem.

* **g2o GN** (g2opy 2.3.0): loads the g2o file our writer makes of the graph at its initial
  estimate (``graph_slam_backend.io.g2o_factors``: every vertex written, ``LANDMARK2`` as
  ``EDGE_SE2_XY``), Gauss-Newton with ``BlockSolverX`` over Eigen's sparse LLT (the fixed-size
  block solvers take one block size; poses and points have two), the first pose fixed (our
  gauge without priors), stopping with ``SparseOptimizerTerminateAction`` at a relative
  chi2 gain below ``rel_tol``. Timed: ``initialize_optimization`` and ``optimize``.
* **GTSAM GN** (4.3.0): the same factors built from our graph: ``BetweenFactorPose2/3`` for
  the pose-pose edges (``Gaussian.Information`` of the file's matrix; in 3D with the
  rotation and translation blocks swapped and the rotation scaled by 1/2 each side, GTSAM's
  tangent being rotation first and a rotation vector), and, since GTSAM's Python wrapper has
  no ``PoseToPointFactor``, a ``CustomFactor`` per observation with the error
  ``R^T (l - t) - z`` and its Jacobians in GTSAM's tangent (Python callbacks: its time is an
  upper bound of what the C++ factor would take); a prior of sigma 1e-6 on the first pose.
  Timed: optimizer construction and ``optimize``.

For TORO-style files with GTSAM's ``BR`` lines (:func:`run_gtsam_load2d`): GTSAM's own
``load2D`` (``NoiseFormatTORO``: the information as written, our ``frame="gtsam"``) and its
C++ ``BearingRangeFactor``, a prior of sigma 1e-6 on the first pose; g2o has no
bearing-range edge.

Every final estimate is scored with our chi2 (``FactorProblem.start``) by the caller.
Benchmark harness code only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graph_slam_backend.geometry import se3
from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.io.g2o_factors import write_factor_graph

PRIOR_SIGMA = 1e-6


@dataclass
class LandmarkPeerResult:
    """One peer run: time, iterations, its own chi2, and the estimate in our convention."""

    solver: str
    time_s: float
    iterations: int
    chi2_final: float
    poses: np.ndarray
    points: np.ndarray


def run_g2o(graph: FactorGraph, workdir: Path, rel_tol: float = 1e-6,
            max_iterations: int = 100) -> LandmarkPeerResult:
    """Run g2o GN on the graph written as g2o (see the module docstring)."""
    import g2opy

    path = workdir / "landmarks_for_g2o.g2o"
    write_factor_graph(graph, path)
    opt = g2opy.SparseOptimizer()
    opt.set_algorithm(g2opy.OptimizationAlgorithmGaussNewton(
        g2opy.BlockSolverX(g2opy.LinearSolverEigenX())))
    if not opt.load(str(path)):
        raise RuntimeError(f"g2o could not load {path}")
    opt.vertex(int(graph.poses.vertex_ids[0])).set_fixed(True)
    terminate = g2opy.SparseOptimizerTerminateAction()
    terminate.set_gain_threshold(rel_tol)
    terminate.set_max_iterations(max_iterations)
    opt.add_post_iteration_action(terminate)
    start = time.perf_counter()
    opt.initialize_optimization()
    iterations = int(opt.optimize(max_iterations))
    elapsed = time.perf_counter() - start
    opt.compute_active_errors()
    vertices = opt.vertices()
    poses = np.array([vertices[int(v)].get_estimate_data() for v in graph.poses.vertex_ids])
    written = _written_ids(graph)
    points = np.array([vertices[int(v)].get_estimate_data() for v in written]).reshape(
        -1, graph.dim)
    return LandmarkPeerResult("g2o-gn", elapsed, iterations, float(opt.chi2()), poses, points)


def _written_ids(graph: FactorGraph) -> np.ndarray:
    ids, pose_ids = graph.point_ids, graph.poses.vertex_ids
    if ids.size and np.isin(ids, pose_ids).any():
        return ids + int(pose_ids.max()) + 1
    return ids


def _observation_2d(z: np.ndarray):  # noqa: ANN202 - a GTSAM callback
    def error(factor, values, jacobians):  # noqa: ANN001, ANN202
        pose = values.atPose2(factor.keys()[0])
        point = values.atPoint2(factor.keys()[1])
        c, s = np.cos(pose.theta()), np.sin(pose.theta())
        d = point - np.array([pose.x(), pose.y()])
        y = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        if jacobians is not None:
            jacobians[0] = np.array([[-1.0, 0.0, y[1]], [0.0, -1.0, -y[0]]])
            jacobians[1] = np.array([[c, s], [-s, c]])
        return y - z
    return error


def _observation_3d(z: np.ndarray, offset: np.ndarray):  # noqa: ANN202 - a GTSAM callback
    rp_t = se3.quat_to_matrix(offset[3:]).T
    p = offset[:3]

    def error(factor, values, jacobians):  # noqa: ANN001, ANN202
        pose = values.atPose3(factor.keys()[0])
        point = values.atPoint3(factor.keys()[1])
        r = pose.rotation().matrix()
        y = r.T @ (point - pose.translation())
        if jacobians is not None:  # GTSAM's Pose3 tangent: rotation first
            jacobians[0] = np.hstack([rp_t @ se3.skew(y), -rp_t])
            jacobians[1] = rp_t @ r.T
        return rp_t @ (y - p) - z
    return error


def _gtsam_graph(graph: FactorGraph):  # noqa: ANN202 - gtsam types
    import gtsam

    fg, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pg, dim = graph.poses, graph.dim
    point_key = pg.num_poses  # points after the poses
    if dim == 2:
        for k, x in enumerate(pg.poses):
            values.insert(k, gtsam.Pose2(*x))
        for i, j, z, w in zip(pg.edge_i, pg.edge_j, pg.measurements, pg.information,
                              strict=True):
            fg.add(gtsam.BetweenFactorPose2(int(i), int(j), gtsam.Pose2(*z),
                                            gtsam.noiseModel.Gaussian.Information(w)))
        for k, p in enumerate(graph.points):
            values.insert(point_key + k, gtsam.Point2(*p))
        fg.add(gtsam.PriorFactorPose2(0, values.atPose2(0),
                                      gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)))
    else:
        for k, x in enumerate(pg.poses):
            values.insert(k, _pose3(x))
        swap = np.r_[3:6, 0:3]
        scale = np.r_[0.5, 0.5, 0.5, 1, 1, 1]
        for i, j, z, w in zip(pg.edge_i, pg.edge_j, pg.measurements, pg.information,
                              strict=True):
            info = w[np.ix_(swap, swap)] * np.outer(scale, scale)
            fg.add(gtsam.BetweenFactorPose3(int(i), int(j), _pose3(z),
                                            gtsam.noiseModel.Gaussian.Information(info)))
        for k, p in enumerate(graph.points):
            values.insert(point_key + k, gtsam.Point3(*p))
        fg.add(gtsam.PriorFactorPose3(0, values.atPose3(0),
                                      gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    obs = graph.observations
    for k in range(obs.count):
        fn = (_observation_2d(obs.measurement[k]) if dim == 2
              else _observation_3d(obs.measurement[k], obs.offset[k]))
        fg.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Information(obs.information[k]),
                                  [int(obs.pose[k]), point_key + int(obs.point[k])], fn))
    return fg, values


def _pose3(x: np.ndarray):  # noqa: ANN202 - gtsam type
    import gtsam

    return gtsam.Pose3(gtsam.Rot3.Quaternion(x[6], x[3], x[4], x[5]), gtsam.Point3(*x[:3]))


def run_gtsam(graph: FactorGraph, rel_tol: float = 1e-6, max_iterations: int = 100
              ) -> LandmarkPeerResult:
    """Run GTSAM GN on the same factors (see the module docstring)."""

    if graph.pose_priors.count or graph.position_priors.count:
        raise ValueError("the GTSAM peer builds pose-pose edges and observations only")
    fg, values = _gtsam_graph(graph)
    result, elapsed, iterations = _gauss_newton(fg, values, rel_tol, max_iterations)
    n = graph.poses.num_poses
    if graph.dim == 2:
        poses = np.array([[p.x(), p.y(), p.theta()] for p in
                          (result.atPose2(k) for k in range(n))])
        points = np.array([result.atPoint2(n + k) for k in range(graph.num_points)])
    else:
        poses = np.array([np.r_[result.atPose3(k).translation(),
                                _quat_xyzw(result.atPose3(k).rotation())] for k in range(n)])
        points = np.array([result.atPoint3(n + k) for k in range(graph.num_points)])
    return LandmarkPeerResult("gtsam-gn", elapsed, iterations,
                              2.0 * fg.error(result), poses, points.reshape(-1, graph.dim))


def _gauss_newton(fg, values, rel_tol: float, max_iterations: int):  # noqa: ANN001, ANN202
    """Run GTSAM's Gauss-Newton (the stopping rule of ``peers``); return the values, s, its
    iterations."""
    import gtsam

    params = gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(rel_tol)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(max_iterations)
    start = time.perf_counter()
    optimizer = gtsam.GaussNewtonOptimizer(fg, values, params)
    result = optimizer.optimize()
    return result, time.perf_counter() - start, int(optimizer.iterations())


def _quat_xyzw(rot) -> np.ndarray:  # noqa: ANN001 - gtsam.Rot3
    q = rot.toQuaternion()
    return np.array([q.x(), q.y(), q.z(), q.w()])


def run_gtsam_load2d(graph: FactorGraph, path: Path, rel_tol: float = 1e-6,
                     max_iterations: int = 100) -> LandmarkPeerResult:
    """Run GTSAM GN on GTSAM's own reading of a ``.graph`` file with ``BR`` lines."""
    import gtsam

    fg, values = gtsam.load2D(str(path), None, 0, False, True,
                              gtsam.NoiseFormat.NoiseFormatTORO)
    first = int(graph.poses.vertex_ids[0])
    fg.add(gtsam.PriorFactorPose2(first, values.atPose2(first),
                                  gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)))
    result, elapsed, iterations = _gauss_newton(fg, values, rel_tol, max_iterations)
    poses = np.array([[result.atPose2(k).x(), result.atPose2(k).y(), result.atPose2(k).theta()]
                      for k in graph.poses.vertex_ids.tolist()])
    points = np.array([result.atPoint2(gtsam.symbol("l", k)) for k in graph.point_ids.tolist()])
    return LandmarkPeerResult("gtsam-gn", elapsed, iterations,
                              2.0 * fg.error(result), poses, points.reshape(-1, 2))
