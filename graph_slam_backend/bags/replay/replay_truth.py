"""Ground truth from a bag and the accuracy (ATE / RPE) of a replay against it."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from graph_slam_backend.geometry import pose7_to_pose, pose_to_pose7
from msg_adapters import ODOMETRY_TYPE, POSE_WITH_COVARIANCE_TYPE

__all__ = ["GROUND_TRUTH_TYPES", "accuracy", "read_ground_truth"]

GROUND_TRUTH_TYPES = (
    "nav_msgs/msg/Path",
    "geometry_msgs/msg/PoseStamped",
    POSE_WITH_COVARIANCE_TYPE,
    ODOMETRY_TYPE,
)


def read_ground_truth(
    messages: list[tuple[str, bytes | memoryview]], typestore: Any
) -> tuple[np.ndarray, np.ndarray] | None:
    """Stamps and ``(K, 7)`` poses from ground-truth messages (Path: the last one)."""
    from msg_adapters import path_to_arrays, pose_to_array, stamp_to_ns

    if not messages:
        return None
    msgtype = messages[-1][0]
    if msgtype == "nav_msgs/msg/Path":
        msg = typestore.deserialize_cdr(messages[-1][1], msgtype)
        stamps, poses = path_to_arrays(msg)
    elif (batch := _pose_stamped(messages)) is not None:
        stamps, poses = batch
    else:
        stamps_l, poses_l = [], []
        for kind, data in messages:
            msg = typestore.deserialize_cdr(data, kind)
            pose = msg.pose if kind == "geometry_msgs/msg/PoseStamped" else msg.pose.pose
            stamps_l.append(stamp_to_ns(msg.header.stamp))
            poses_l.append(pose_to_array(pose))
        stamps, poses = np.asarray(stamps_l, dtype=np.int64), np.asarray(poses_l)
    if stamps.size == 0:
        return None
    order = np.argsort(stamps, kind="stable")
    return stamps[order], poses[order]


def _pose_stamped(messages: list[tuple[str, bytes | memoryview]]) -> tuple | None:
    """:func:`read_ground_truth` of ``PoseStamped`` messages decoded at once, or ``None``.

    The values of the loop (``deserialize_cdr``, ``pose_to_array``'s normalization with
    ``math.hypot``) when every message decodes by :func:`~.cdr_batch.decode_pose_stamped`
    and every pose is clearly valid; else ``None`` (the loop decides, and raises).
    """
    from graph_slam_backend.bags.bag_io.cdr_batch import decode_pose_stamped
    from graph_slam_backend.validation.batch_checks import poses_cleared
    from msg_adapters.pose import DEFAULT_POSE_LIMITS

    if any(kind != "geometry_msgs/msg/PoseStamped" for kind, _ in messages):
        return None
    decoded = decode_pose_stamped([data for _, data in messages])
    if decoded is None:
        return None
    stamps, raw = decoded
    limits = DEFAULT_POSE_LIMITS
    if not poses_cleared(raw, limits.max_translation, limits.quaternion_tolerance).all():
        return None
    poses = []
    for x, y, z, qx, qy, qz, qw in raw.tolist():
        norm = math.hypot(qx, qy, qz, qw)
        poses.append([x, y, z, qx / norm, qy / norm, qz / norm, qw / norm])
    return stamps, np.array(poses)


def accuracy(
    keyframe_stamps: np.ndarray,
    optimized: np.ndarray,
    odometry: np.ndarray,
    ground_truth: tuple[np.ndarray, np.ndarray],
    dim: int,
) -> tuple[dict, np.ndarray | None]:
    """ATE / RPE of the raw odometry and of the optimized keyframes against ground truth.

    Returns
    -------
    accuracy : dict
        The ``summary.json`` entry.
    reference : tuple or None
        ``(stamps (M,), poses7 (M, 7))``: the ground truth at the keyframe stamps inside its
        time range (what the errors compare against), or ``None``.
    """
    from graph_slam_backend.eval.trajectory_metrics import (
        absolute_trajectory_error,
        interpolate_reference,
        relative_pose_error,
    )

    gt_stamps, gt7 = ground_truth
    gt = pose7_to_pose(gt7, dim)
    mask, ref = interpolate_reference(keyframe_stamps, gt_stamps, gt)
    out: dict[str, Any] = {"keyframes_matched": int(mask.sum()),
                           "keyframes": int(keyframe_stamps.size)}
    if mask.sum() < 2:
        out["note"] = "fewer than two keyframes inside the ground-truth time range"
        return out, None
    for name, est in (("raw_odometry", odometry[mask]), ("optimized", optimized[mask])):
        ate = absolute_trajectory_error(est, ref)
        out[name] = {
            "ate": ate.to_dict(),
            "rpe": relative_pose_error(est, ref).to_dict(),
        }
    out["ate_rmse_m"] = {k: out[k]["ate"]["rmse_m"] for k in ("raw_odometry", "optimized")}
    return out, (keyframe_stamps[mask], pose_to_pose7(ref, dim))

