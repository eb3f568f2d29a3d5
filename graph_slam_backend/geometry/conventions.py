"""Conventions used throughout graph_slam_backend, stated once.

Poses
-----
* 2D: ``(x, y, theta)`` with ``theta`` in radians, wrapped to ``[-pi, pi)``.
* 3D: ``(x, y, z, qx, qy, qz, qw)``: translation followed by a unit quaternion in the
  ``(x, y, z, w)`` order used by ROS messages and by g2o files.
* All functions are batch-first: arrays of shape ``(..., 3)`` or ``(..., 7)``.

Tangent vectors and errors (translation first)
----------------------------------------------
* 2D: ``(dx, dy, dtheta)``. The error of an edge is g2o's ``EDGE_SE2``:
  ``e = t2v(Z^-1 * X_i^-1 * X_j)``. Increments are added component-wise to
  ``(x, y, theta)`` as g2o's ``VertexSE2`` does.
* 3D: ``(dx, dy, dz, qx, qy, qz)``. The error of an edge is g2o's ``EDGE_SE3:QUAT``:
  the translation of ``E = Z^-1 * X_i^-1 * X_j`` and the vector part of its quaternion
  taken with ``w >= 0``. Increments are applied on the right, ``X <- X * v2t(d)``, where the
  rotation part of ``d`` is a quaternion vector part (``w = sqrt(1 - |v|^2)``), as g2o's
  ``VertexSE3`` does. ``chi2 = sum e^T Omega e`` is therefore the number g2o reports.
* Information matrices are expressed in that error parameterization: 3x3 in 2D, 6x6 in 3D.

ROS covariances
---------------
* A ROS covariance is the row-major 6x6 over ``(x, y, z, rot_x, rot_y, rot_z)``, the rotation
  part over a rotation vector in radians. The 2D block is rows/cols ``(0, 1, 5)``.
* The quaternion vector part is half the rotation vector to first order, so a ROS 3D
  covariance converts to g2o's parameterization as ``J C J^T`` with
  ``J = diag(1, 1, 1, 1/2, 1/2, 1/2)``; that conversion lives in
  :mod:`graph_slam_backend.noise.information` and nowhere else.

Units, frames, stamps
---------------------
* REP 103 units (metres, radians, seconds); REP 105 frames ``map``, ``odom``, ``base_link``.
* Stamps inside the back-end are integer nanoseconds.
"""

POSE_SIZE = {2: 3, 3: 7}
"""Number of numbers that store one pose, by dimension."""

TANGENT_SIZE = {2: 3, 3: 6}
"""Number of degrees of freedom of one pose, by dimension."""
