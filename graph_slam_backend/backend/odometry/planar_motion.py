"""Noticing 3D odometry fed to the 2D back-end (ROS-free, O(1) per message).

In ``mode: 2d`` only ``(x, y, yaw)`` of an odometry pose is used; a 3D bag or stream is
flattened.  :class:`PlanarMotionWatch` compares every accepted pose with the first one: a
pose farther along z than ``planar_z_tolerance`` plus ``planar_z_drift`` times the
distance travelled in the plane since the first one (odometry's z drifts with distance: a
lidar odometry on a flat floor moves its z by tenths of a metre over a hundred metres,
while a ramp climbs a metre in ten), or whose tilt (the angle of its z axis from the
vertical: roll and pitch) differs from the first one's by more than
``planar_tilt_tolerance``, is counted (``odometry_out_of_plane``) and the first such pose
is warned about once, naming the numbers and the parameters.  A constant mounting tilt
or height is not motion and does not count.  The node and replay both warn, since both
drive the back-end through the session.  :meth:`PlanarMotionWatch.add_run` takes many poses
at once, vectorised, with exactly the decisions of :meth:`PlanarMotionWatch.add` on each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from graph_slam_backend.backend.counters import LOG

__all__ = ["PlanarMotionWatch", "tilt_between"]

#: A vectorised tilt within this margin (relative, and absolute in rad) of its tolerance is
#: decided by :meth:`add` (numpy's ``arccos`` and ``math.acos`` may differ in the last bit).
_MARGIN = 1e-9


def tilt_between(q0: Sequence[float], q1: Sequence[float]) -> float:
    """Change of tilt (rad) between two unit quaternions ``(qx, qy, qz, qw)``.

    The tilt of an orientation is the angle of its z axis from the vertical (roll and pitch
    together; yaw does not change it), so a constant mounting tilt is no change.
    """
    return abs(_tilt(q1) - _tilt(q0))


def _tilt(q: Sequence[float]) -> float:
    x, y = q[0], q[1]
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))


class PlanarMotionWatch:
    """Counts odometry poses that leave the plane of the first one (see the module docstring).

    Parameters
    ----------
    z_tolerance
        Metres along z from the first pose (``planar_z_tolerance``).
    tilt_tolerance
        Radians of roll / pitch against the first orientation (``planar_tilt_tolerance``).
    z_drift
        Metres along z allowed on top of ``z_tolerance`` per metre travelled in the plane
        (``planar_z_drift``).
    """

    def __init__(self, z_tolerance: float, tilt_tolerance: float, z_drift: float = 0.0
                 ) -> None:
        self.z_tolerance = float(z_tolerance)
        self.tilt_tolerance = float(tilt_tolerance)
        self.z_drift = float(z_drift)
        self.out_of_plane = 0
        self.travelled = 0.0  # metres in the plane since the first pose
        self._first: tuple[float, ...] | None = None
        self._last_xy = (0.0, 0.0)
        self._warned = False

    def restart(self) -> None:
        """Take the next pose as the new reference (after a reset); the count is kept."""
        self._first = None
        self.travelled = 0.0

    def add(self, stamp_ns: int, pose7: Sequence[float]) -> bool:
        """Take an accepted pose ``(x, y, z, qx, qy, qz, qw)``; return whether it is off-plane."""
        pose = tuple(float(v) for v in pose7)
        if self._first is None:
            self._first, self._last_xy = pose, pose[:2]
            return False
        self.travelled += math.hypot(pose[0] - self._last_xy[0], pose[1] - self._last_xy[1])
        self._last_xy = pose[:2]
        return self._judge(stamp_ns, pose, self.travelled)

    def _judge(self, stamp_ns: int, pose: tuple[float, ...], travelled: float) -> bool:
        """Count (and warn about the first) pose off the plane, ``travelled`` metres on."""
        dz = abs(pose[2] - self._first[2])
        allowed = self.z_tolerance + self.z_drift * travelled
        tilt = tilt_between(self._first[3:], pose[3:])
        if not (dz > allowed or tilt > self.tilt_tolerance):
            return False
        self.out_of_plane += 1
        if not self._warned:
            self._warned = True
            LOG.warning(
                "odometry at %.9f s leaves the plane in mode 2d: z %.3f m from the first pose "
                "after %.1f m travelled (planar_z_tolerance %g m + planar_z_drift %g per m), "
                "tilted %.3f rad (planar_tilt_tolerance %g rad); z, roll and pitch are "
                "dropped. If the motion is 3D, use mode 3d (warned once; counter "
                "odometry_out_of_plane)",
                stamp_ns / 1e9, dz, travelled, self.z_tolerance, self.z_drift, tilt,
                self.tilt_tolerance,
            )
        return True

    def add_run(self, stamps_ns: Any, poses7: Any, accepted: Sequence[bool]) -> None:
        """:meth:`add` on each accepted pose of ``(N, 7)`` poses, in order, vectorised.

        A pose the vectorised test does not clearly keep in the plane goes through
        :meth:`add` (the count and the warning are :meth:`add`'s).
        """
        poses = np.asarray(poses7, dtype=float)
        if all(accepted):  # the common case: no copy
            rows = np.arange(len(accepted))
        else:
            rows = np.flatnonzero(np.asarray(accepted, dtype=bool))
            poses = poses[rows]
        if not rows.size:
            return
        if self._first is None:
            self.add(int(stamps_ns[rows[0]]), poses[0])
            rows, poses = rows[1:], poses[1:]
        if not rows.size:
            return
        first = self._first
        dx, dy = np.empty(rows.size), np.empty(rows.size)  # the steps, as np.diff gives them
        dx[0], dy[0] = poses[0, 0] - self._last_xy[0], poses[0, 1] - self._last_xy[1]
        np.subtract(poses[1:, 0], poses[:-1, 0], out=dx[1:])
        np.subtract(poses[1:, 1], poses[:-1, 1], out=dy[1:])
        travelled = self.travelled + np.cumsum(np.hypot(dx, dy))
        x, y = poses[:, 3], poses[:, 4]
        tilt = np.abs(np.arccos(np.minimum(np.maximum(1.0 - 2.0 * (x * x + y * y), -1.0), 1.0))
                      - _tilt(first[3:]))
        allowed = self.z_tolerance + self.z_drift * travelled
        maybe = ~(np.abs(poses[:, 2] - first[2]) <= allowed * (1.0 - _MARGIN) - _MARGIN) | ~(
            tilt <= self.tilt_tolerance * (1.0 - _MARGIN) - _MARGIN)
        for q in np.flatnonzero(maybe).tolist():
            self._judge(int(stamps_ns[rows[q]]), tuple(poses[q].tolist()), float(travelled[q]))
        self.travelled = float(travelled[-1])
        self._last_xy = tuple(poses[-1, :2].tolist())
