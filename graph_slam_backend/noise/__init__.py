"""Covariance and information matrices: ROS <-> g2o charts, covariance <-> information,
propagation through poses (numpy only).
"""
