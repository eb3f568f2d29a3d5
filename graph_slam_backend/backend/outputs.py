"""What the back-end publishes: map -> odom, the corrected pose with its covariance, markers.

Covariance frames
-----------------
Published covariances (:meth:`PublishedQuantities.corrected_pose`) are ROS ordered, along the
``map_frame`` axes.  The marginal covariance of the last keyframe comes from the graph
(:mod:`graph_slam_backend.solver.marginals`) once per estimate and set of loop closures, and
is carried along the newer keyframes and the odometry since by first-order propagation.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.backend.closures.book import ClosureBook
from graph_slam_backend.backend.counters import LOG
from graph_slam_backend.backend.keyframe_store import KeyframeStore
from graph_slam_backend.backend.odometry.intake import OdometryIntake
from graph_slam_backend.backend.results import CorrectedPose, GraphSegments
from graph_slam_backend.geometry import group, pose_to_pose7
from graph_slam_backend.graph.pose_graph import EdgeKind
from graph_slam_backend.noise.information import embed_2d, g2o_to_ros_covariance
from graph_slam_backend.noise.propagation import (
    body_to_parent_covariance,
    parent_to_body_covariance,
    propagate_covariance,
)

__all__ = ["PublishedQuantities"]

_IDENTITY_POSE7 = pose_to_pose7(np.zeros(3), 2)


class PublishedQuantities:
    """The published quantities, computed from the keyframes, the odometry and the closures.

    Holds the cached marginal covariance of the last keyframe (see
    :meth:`_last_keyframe_covariance`).
    """

    def __init__(
        self, store: KeyframeStore, intake: OdometryIntake, closures: ClosureBook
    ) -> None:
        self.dim = intake.dim
        self._store = store
        self._intake = intake
        self._closures = closures
        self._marginal_cache: tuple[tuple[int, int], int, np.ndarray] | None = None

    def map_to_odom(self) -> np.ndarray:
        """``T_map_odom = X_last_keyframe * inv(O_last_keyframe)`` as a ROS pose (see Backend)."""
        if not self._store.size:
            return _IDENTITY_POSE7.copy()
        g = group(self.dim)
        x = self._store.flush().poses[-1]
        o = self._store.odometry.view()[-1]
        return pose_to_pose7(g.compose(x, g.inverse(o)), self.dim)

    # ----------------------------------------------------------------- covariance
    def _marginal_body(self, index: int) -> np.ndarray:
        """Marginal covariance of keyframe ``index`` from the graph, body frame, ROS order.

        The incremental optimizer's root marginal (:attr:`KeyframeStore.marginal_hint`) is
        taken when it is for this keyframe and estimate; else the graph is factored.
        """
        from graph_slam_backend.solver.marginals import marginal_covariances

        store = self._store
        graph = store.flush()
        hint = store.marginal_hint
        key = (store.estimate_version, store.closure_version)
        try:
            if hint is not None and hint[0] == key and hint[1] == index:
                cov = hint[2]
            else:
                cov = np.asarray(marginal_covariances(graph, [index])[0], dtype=float)
        except Exception as exc:  # numerical trouble must not stop the pose output
            LOG.warning("marginal covariance of keyframe %d failed: %s", index, exc)
            d = group(self.dim).TANGENT_SIZE
            return np.zeros((d, d))
        if self.dim == 2:  # 2D increments are component-wise: the marginal is along map axes
            return parent_to_body_covariance(cov, graph.poses[index], 2)
        return g2o_to_ros_covariance(cov)  # 3D: right increments, g2o parameterization

    def _edge_covariance_ros(self, edge: int) -> np.ndarray:
        """Covariance of an edge (inverse information) in ROS parameterization."""
        cov = np.linalg.inv(self._store.flush().information[edge])
        return cov if self.dim == 2 else g2o_to_ros_covariance(cov)

    def _last_keyframe_covariance(self) -> np.ndarray:
        """Marginal covariance of the last keyframe (body frame, ROS order), cached.

        The marginal is computed from the graph once per estimate and set of loop closures.
        Keyframes added since are leaves hanging off that keyframe by odometry edges with
        zero error, so their marginal is the first-order propagation along those edges,
        ``C_m = Ad(z_m^-1) C_{m-1} Ad(z_m^-1)^T + Cov(z_m)``; the cache is advanced that way
        instead of refactorizing the graph for every new keyframe.
        """
        store = self._store
        graph = store.flush()
        key = (store.estimate_version, store.closure_version)
        last = graph.num_poses - 1
        cache = self._marginal_cache
        if cache is None or cache[0] != key or cache[1] > last:
            cache = (key, last, self._marginal_body(last))
        start, cov = cache[1], cache[2]
        g = group(self.dim)
        for m in range(start + 1, last + 1):
            edge = int(store.edge_into.view()[m])
            z = graph.measurements[edge]
            cov = propagate_covariance(cov, g.adjoint(g.inverse(z)))
            cov = cov + self._edge_covariance_ros(edge)
        self._marginal_cache = (key, last, cov)
        return cov

    def corrected_pose(self) -> CorrectedPose | None:
        """Latest odometry pose mapped through :meth:`map_to_odom`, with its covariance.

        See :meth:`Backend.corrected_pose`.
        """
        intake = self._intake
        if intake.last_stamp is None or not self._store.size:
            return None
        g = group(self.dim)
        rel = intake.rel
        x_now = g.compose(self._store.flush().poses[-1], rel)
        body = self._last_keyframe_covariance()
        cov = propagate_covariance(body, g.adjoint(g.inverse(rel)))
        if intake.config.odometry_covariance != "fixed":
            motion, defaulted = intake.interval.covariance(rel)
            if not defaulted:
                cov = cov + motion
        cov_map = body_to_parent_covariance(cov, x_now, self.dim)
        cov6 = embed_2d(cov_map) if self.dim == 2 else 0.5 * (cov_map + cov_map.T)
        return CorrectedPose(intake.last_stamp, pose_to_pose7(x_now, self.dim), cov6)

    # ----------------------------------------------------------------- markers
    def graph_segments(self) -> GraphSegments:
        """Keyframe positions and edges as segments (map frame), for markers."""
        graph = self._store.flush()
        poses = graph.poses
        pos = np.zeros((poses.shape[0], 3))
        pos[:, :self.dim] = poses[:, :self.dim]  # the translation
        kind = graph.edge_kind
        segments = np.stack([pos[graph.edge_i], pos[graph.edge_j]], axis=1)
        pairs = [(a, b) for a, b, _ in self._closures.rejected if a < len(pos) and b < len(pos)]
        rejected = np.zeros((len(pairs), 2, 3))
        if pairs:
            ij = np.asarray(pairs)
            rejected = np.stack([pos[ij[:, 0]], pos[ij[:, 1]]], axis=1)
        return GraphSegments(
            positions=pos,
            odometry=segments[kind == EdgeKind.ODOMETRY],
            loops=segments[kind == EdgeKind.LOOP_CLOSURE],
            rejected=rejected,
        )
