"""graph_slam_backend: the optimization back-end of a graph-based SLAM system.

The core (:mod:`~graph_slam_backend.graph`, :mod:`~graph_slam_backend.residuals`,
:mod:`~graph_slam_backend.solver`, :mod:`~graph_slam_backend.covariance`,
:mod:`~graph_slam_backend.g2o_io`) imports numpy and scipy only. Conventions are stated in
:mod:`graph_slam_backend.conventions`.
"""

__version__ = "0.1.0"
