"""Least squares on a pose graph (numpy and scipy only).

Residuals and Jacobians, the sparse linear system, sparse Cholesky, Gauss-Newton /
Levenberg-Marquardt, chordal initialization, robust kernels, the robust pipeline, the
consistency gate and marginal covariances.
"""
