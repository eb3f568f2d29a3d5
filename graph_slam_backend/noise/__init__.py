"""Covariance and information matrices (numpy only).

:mod:`.charts` (the 2D block, ROS <-> g2o parameterization), :mod:`.information`
(covariance <-> information, on top of :mod:`graph_slam_backend.validation.covariance`) and
:mod:`.propagation` (moving covariances across frames and poses).
"""
