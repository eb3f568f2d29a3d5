"""Readers: whole messages (rclpy or rosbags) -> numpy arrays.

Duck typed on field names; both message families work.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .covariance import covariance_from_msg
from .pose import DEFAULT_POSE_LIMITS, PoseLimits, pose_to_array, validate_pose7
from .stamps import stamp_to_ns

__all__ = ["odometry_to_arrays", "path_to_arrays", "pose_with_covariance_to_arrays"]


def pose_with_covariance_to_arrays(
    msg: Any, limits: PoseLimits = DEFAULT_POSE_LIMITS
) -> tuple[int, str, NDArray[np.float64], NDArray[np.float64]]:
    """Read a ``geometry_msgs/PoseWithCovarianceStamped``.

    Returns
    -------
    stamp_ns : int
    frame_id : str
    pose7 : numpy.ndarray
        ``(7,)``, validated, unit quaternion.
    cov6 : numpy.ndarray
        ``(6, 6)`` ROS covariance as published (not validated; see
        :func:`graph_slam_backend.noise.information.covariance_to_information`).

    Raises
    ------
    InvalidPoseError, ValueError
    """
    stamp_ns = stamp_to_ns(msg.header.stamp)
    pose7 = pose_to_array(msg.pose.pose, limits, field="pose.pose")
    cov6 = covariance_from_msg(msg.pose.covariance, field="pose.covariance")
    return stamp_ns, str(msg.header.frame_id), pose7, cov6


def odometry_to_arrays(
    msg: Any, limits: PoseLimits = DEFAULT_POSE_LIMITS
) -> tuple[int, str, str, NDArray[np.float64], NDArray[np.float64]]:
    """Read the pose part of a ``nav_msgs/Odometry``.

    Returns
    -------
    stamp_ns, frame_id, child_frame_id, pose7 (7,), cov6 (6, 6)
    """
    stamp_ns = stamp_to_ns(msg.header.stamp)
    pose7 = pose_to_array(msg.pose.pose, limits, field="pose.pose")
    cov6 = covariance_from_msg(msg.pose.covariance, field="pose.covariance")
    return stamp_ns, str(msg.header.frame_id), str(msg.child_frame_id), pose7, cov6


def path_to_arrays(
    msg: Any, limits: PoseLimits = DEFAULT_POSE_LIMITS
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Read a ``nav_msgs/Path``.

    Returns
    -------
    stamps_ns : numpy.ndarray
        ``(N,)`` int64 stamps of the poses (``poses[k].header.stamp``).
    poses7 : numpy.ndarray
        ``(N, 7)``, validated in one vectorised pass.
    """
    n = len(msg.poses)
    stamps = np.empty(n, dtype=np.int64)
    flat = np.empty((n, 7))
    for k, ps in enumerate(msg.poses):
        stamps[k] = stamp_to_ns(ps.header.stamp)
        p, q = ps.pose.position, ps.pose.orientation
        flat[k] = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    return stamps, validate_pose7(flat, limits, field="poses")
