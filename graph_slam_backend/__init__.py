"""graph_slam_backend: the optimization back-end of a graph-based SLAM system.

The core (:mod:`~graph_slam_backend.graph.pose_graph`, :mod:`~graph_slam_backend.solver.residuals`,
:mod:`~graph_slam_backend.solver.optimizer`, :mod:`~graph_slam_backend.solver.marginals`,
:mod:`~graph_slam_backend.io.g2o`) imports numpy and scipy only. Conventions are stated in
:mod:`graph_slam_backend.geometry.conventions`.
"""

__version__ = "0.1.0"
