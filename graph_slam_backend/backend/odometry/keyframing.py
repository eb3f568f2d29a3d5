"""Keyframe policy and the covariance of the odometry between two keyframes.

Perturbation convention
-----------------------
All covariances here are over ROS-ordered tangent vectors, translation first:
``(x, y, yaw)`` in 2D, ``(x, y, z, rot_x, rot_y, rot_z)`` (rotation vector) in 3D.
A *body-frame* covariance ``C`` of a pose ``T`` describes a right perturbation,
``T_true = T * Exp(eps)``, ``eps ~ N(0, C)``.  This is the frame in which pose-graph edge
errors ``t2v(Z^-1 X_i^-1 X_j)`` live, so a body-frame covariance of a relative motion is
directly the covariance of the edge measurement (before the ROS -> g2o change of
parameterization done by :mod:`graph_slam_backend.noise.information`).

The adjoint ``Ad(T)`` moves a perturbation across a pose, ``T Exp(eps) = Exp(Ad(T) eps) T``:

* 2D, ``T = (x, y, theta)``: ``Ad = [[R, (y, -x)^T], [0, 0, 1]]``;
* 3D, ``T = (t, R)``: ``Ad = [[R, [t]x R], [0, R]]``.

Compounding ``odometry_covariance: delta``
------------------------------------------
Message ``m`` carries the covariance ``C_m`` of the motion ``d_m`` since message ``m - 1``, in
the body frame at ``m``.  With ``D_m = d_1 ... d_m`` the motion since the keyframe, the
usual first-order recursion is ``Cov_m = Ad(d_m^-1) Cov_{m-1} Ad(d_m^-1)^T + C_m``.  Its
closed form, used here because it needs no per-message matrix products, is

    Cov_n = Ad(D_n^-1) S_n Ad(D_n^-1)^T,   S_n = sum_m Ad(D_m) C_m Ad(D_m)^T,

(``S_n`` is the same uncertainty expressed in the keyframe's frame: each message's
perturbation moved to the keyframe through ``Ad(D_m)``).  ``S`` is a plain sum, so messages
are buffered and folded into it in vectorised batches.

Deriving ``odometry_covariance: absolute``
------------------------------------------
An accumulated odometry pose's ROS covariance is in the odom frame (header frame): the
translation error along the odom axes and the rotation error about the odom axes.  Its
body-frame form is ``diag(R^T, R^T) C diag(R, R)`` (2D: ``diag(R^T, 1) C diag(R, 1)``).
With ``O_j = O_i D`` and independent errors,
``Cov_j = Ad(D^-1) Cov_i Ad(D^-1)^T + Cov_D`` (all body frame), so

    Cov_D = Cov_j - Ad(D^-1) Cov_i Ad(D^-1)^T,

expressed in the body frame at keyframe ``j`` (the edge's frame), with its eigenvalues
floored to keep it positive definite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graph_slam_backend.geometry import group
from graph_slam_backend.noise.propagation import (
    floor_covariance,
    parent_to_body_covariance,
    propagate_covariance,
)

__all__ = ["IntervalCovariance", "KeyframePolicy", "motion_magnitude"]

_FOLD_BATCH = 256


def motion_magnitude(relative: np.ndarray, dim: int) -> tuple[float, float]:
    """Measure a relative pose: translation length (m), rotation angle (rad, in ``[0, pi]``)."""
    if dim == 2:
        return math.hypot(relative[0], relative[1]), abs(relative[2])
    distance = math.sqrt(relative[0] ** 2 + relative[1] ** 2 + relative[2] ** 2)
    vector = math.sqrt(relative[3] ** 2 + relative[4] ** 2 + relative[5] ** 2)
    return distance, 2.0 * math.atan2(vector, abs(relative[6]))


@dataclass(frozen=True)
class KeyframePolicy:
    """When the motion since the last keyframe makes a new keyframe.

    A keyframe is made once the robot has moved at least ``distance`` (m), or turned at
    least ``angle`` (rad), or ``time_ns`` (> 0) nanoseconds have passed since the last
    keyframe.  ``distance = 0`` (or ``angle = 0``) makes every message a keyframe;
    ``time_ns = 0`` disables the time criterion.
    """

    distance: float = 0.5
    angle: float = 0.35
    time_ns: int = 0

    @classmethod
    def from_config(cls, config: object) -> KeyframePolicy:
        """From a :class:`~graph_slam_backend.params.config.BackendConfig`."""
        return cls(
            float(config.keyframe_distance),
            float(config.keyframe_angle),
            int(round(config.keyframe_time * 1e9)),
        )

    def is_keyframe(self, distance: float, angle: float, elapsed_ns: int) -> bool:
        """Whether motion ``(distance, angle)`` over ``elapsed_ns`` makes a keyframe."""
        return (
            distance >= self.distance
            or angle >= self.angle
            or (self.time_ns > 0 and elapsed_ns >= self.time_ns)
        )


class IntervalCovariance:
    """Covariance of the odometry motion since the last keyframe (body frame, ROS order).

    Parameters
    ----------
    dim
        2 or 3.
    mode
        ``'delta'``, ``'absolute'`` or ``'fixed'`` (see the module docstring).
    default_cov
        Body-frame covariance of one keyframe-to-keyframe motion used in ``'fixed'`` mode
        and whenever a covariance in the interval was unknown, ``(d, d)``.
    floor
        Eigenvalue floor of the derived covariance in ``'absolute'`` mode.
    """

    def __init__(self, dim: int, mode: str, default_cov: np.ndarray, floor: float) -> None:
        if mode not in ("delta", "absolute", "fixed"):
            raise ValueError(f"odometry covariance mode must be delta|absolute|fixed, got {mode!r}")
        self.dim = dim
        self.mode = mode
        self.d = group(dim).TANGENT_SIZE
        self.default_cov = np.array(default_cov, dtype=float)
        self.floor = float(floor)
        self._rel = np.zeros((_FOLD_BATCH, group(dim).POSE_SIZE))
        self._cov = np.zeros((_FOLD_BATCH, self.d, self.d))
        self.reset(None)

    def reset(self, keyframe_cov_body: np.ndarray | None) -> None:
        """Start a new interval at a keyframe.

        Parameters
        ----------
        keyframe_cov_body
            ``'absolute'`` mode: the body-frame covariance of the keyframe's accumulated
            odometry pose (``None`` if unknown).  Ignored otherwise.
        """
        self._count = 0
        self._sum = np.zeros((self.d, self.d))
        self.messages = 0
        self.unknown = False
        self.start_cov = keyframe_cov_body
        self._latest: tuple[np.ndarray, np.ndarray | None] | None = None
        self._latest_body: np.ndarray | None = None

    def add_delta(self, relative: np.ndarray, cov: np.ndarray | None) -> None:
        """``'delta'`` mode: add a message's motion covariance.

        Parameters
        ----------
        relative
            Pose of this message in the keyframe's odometry frame, ``D_m``.
        cov
            ``(d, d)`` body-frame covariance of the motion since the previous message, or
            ``None`` if unknown (the interval then falls back to ``default_cov``).
        """
        self.messages += 1
        if cov is None:
            self.unknown = True
            return
        if self._count == _FOLD_BATCH:
            self._fold()
        self._rel[self._count] = relative
        self._cov[self._count] = cov
        self._count += 1

    def set_absolute(self, cov_parent: np.ndarray | None, pose: np.ndarray) -> None:
        """``'absolute'`` mode: the latest message's covariance (odom axes; ``None``: unknown).

        Parameters
        ----------
        cov_parent
            ``(d, d)`` covariance of the accumulated pose along the odom frame axes.
        pose
            The accumulated odometry pose (used to rotate the covariance into the body
            frame, lazily).
        """
        self.messages += 1
        self._latest = None if cov_parent is None else (cov_parent, pose)
        self._latest_body = None

    @property
    def latest_cov(self) -> np.ndarray | None:
        """``'absolute'`` mode: body-frame covariance of the latest message (``None``: unknown)."""
        if self._latest is not None and self._latest_body is None:
            self._latest_body = parent_to_body_covariance(*self._latest, self.dim)
        return self._latest_body

    @latest_cov.setter
    def latest_cov(self, cov_body: np.ndarray | None) -> None:
        self._latest = None if cov_body is None else (cov_body, None)
        self._latest_body = cov_body

    def add_run(self, relative: np.ndarray, cov: np.ndarray | None,
                ends: list[int]) -> list[tuple[np.ndarray, bool]]:
        """:meth:`add_delta` on each of many messages, :meth:`covariance` at each keyframe.

        The same arithmetic element by element as one call per message, vectorised: every
        message's motion is moved to its keyframe at once and summed in the folds
        :meth:`add_delta` would make; the messages after the last keyframe wait in the buffer.
        ``'delta'`` or ``'fixed'`` mode.

        Parameters
        ----------
        relative
            ``(N, 3|7)``: pose of each message in the odometry frame of its interval's keyframe.
        cov
            ``(N, d, d)`` body-frame motion covariances (``'fixed'`` mode: ignored, may be
            ``None``).
        ends
            Increasing rows that make a keyframe: the interval restarts after each
            (:meth:`reset`, ``'delta'`` / ``'fixed'``: no start covariance).

        Returns
        -------
        list of (numpy.ndarray, bool)
            :meth:`covariance` at each of ``ends``.
        """
        if self.mode == "absolute" or (self.mode == "delta" and cov is None):
            raise ValueError("add_run takes 'delta' motions with covariances, or 'fixed' mode")
        n, delta = relative.shape[0], self.mode == "delta"
        out: list[tuple[np.ndarray, bool]] = []
        if delta and ends:
            lie, held, start = group(self.dim), self._count, 0
            moved = propagate_covariance(np.concatenate([self._cov[:held], cov[:ends[-1] + 1]]),
                                         lie.adjoint(np.concatenate([self._rel[:held],
                                                                     relative[:ends[-1] + 1]])))
            backs = lie.adjoint(lie.inverse(relative[ends]))
            for k, end in enumerate(ends):
                stop = held + end + 1
                if self.unknown:
                    out.append((self.default_cov.copy(), True))
                else:
                    for a in range(start, stop, _FOLD_BATCH):
                        self._sum += moved[a:min(a + _FOLD_BATCH, stop)].sum(axis=0)
                    out.append((propagate_covariance(self._sum, backs[k]), False))
                self.reset(None)
                start = stop
        elif ends:
            out = [(self.default_cov.copy(), False) for _ in ends]
            self.reset(None)
        last = ends[-1] if ends else -1
        self.messages += n - 1 - last
        if delta:
            self._buffer(relative[last + 1:], cov[last + 1:])
        return out

    def _buffer(self, relative: np.ndarray, cov: np.ndarray) -> None:
        """Append motions to the buffer, folding it when full (as :meth:`add_delta`)."""
        k = 0
        while k < relative.shape[0]:
            if self._count == _FOLD_BATCH:
                self._fold()
            take = min(_FOLD_BATCH - self._count, relative.shape[0] - k)
            self._rel[self._count:self._count + take] = relative[k:k + take]
            self._cov[self._count:self._count + take] = cov[k:k + take]
            self._count += take
            k += take

    def _fold(self) -> None:
        n = self._count
        if n:
            a = group(self.dim).adjoint(self._rel[:n])
            self._sum += propagate_covariance(self._cov[:n], a).sum(axis=0)
            self._count = 0

    def _back_adjoint(self, relative: np.ndarray) -> np.ndarray:
        """``Ad(D^-1)``: moves a perturbation from the keyframe to the end of ``relative``."""
        lie = group(self.dim)
        return lie.adjoint(lie.inverse(relative))

    def covariance(self, relative: np.ndarray) -> tuple[np.ndarray, bool]:
        """Covariance of the motion ``relative`` since the keyframe.

        Returns
        -------
        cov : numpy.ndarray
            ``(d, d)``, body frame at the end of the motion.
        defaulted : bool
            Whether ``default_cov`` was used because a covariance was unknown.
        """
        if self.mode == "fixed":
            return self.default_cov.copy(), False
        if self.mode == "delta":
            if self.unknown:
                return self.default_cov.copy(), True
            self._fold()
            back = self._back_adjoint(relative)
            return propagate_covariance(self._sum, back), False
        if self.start_cov is None or (self.messages and self.latest_cov is None):
            return self.default_cov.copy(), True
        if not self.messages:
            return np.zeros((self.d, self.d)), False
        back = self._back_adjoint(relative)
        derived = self.latest_cov - propagate_covariance(self.start_cov, back)
        return floor_covariance(derived, self.floor), False

    def state(self) -> dict:
        """JSON-friendly state (for saving a run mid-interval)."""
        self._fold()
        return {
            "sum": self._sum.tolist(),
            "messages": self.messages,
            "unknown": self.unknown,
            "start_cov": None if self.start_cov is None else np.asarray(self.start_cov).tolist(),
            "latest_cov": None if self.latest_cov is None else np.asarray(self.latest_cov).tolist(),
        }

    def restore(self, state: dict) -> None:
        """Inverse of :meth:`state`."""
        self.reset(None if state["start_cov"] is None else np.array(state["start_cov"]))
        self._sum = np.array(state["sum"], dtype=float).reshape(self.d, self.d)
        self.messages = int(state["messages"])
        self.unknown = bool(state["unknown"])
        if state["latest_cov"] is not None:
            self.latest_cov = np.array(state["latest_cov"], dtype=float)

