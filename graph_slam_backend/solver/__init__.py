"""Least squares on a pose graph: residuals and Jacobians, the sparse linear system, sparse
Cholesky, Gauss-Newton / Levenberg-Marquardt, chordal initialization, robust kernels, the
robust pipeline, the consistency gate and marginal covariances (numpy and scipy only).
"""
