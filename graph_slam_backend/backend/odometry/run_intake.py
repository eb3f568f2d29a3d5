"""The batched odometry intake: runs of consecutive messages on the common path at once.

:meth:`BatchedOdometryIntake.add_batch` (:meth:`Backend.add_odometry_batch`) takes many
odometry messages and gives each exactly the outcome, the counters and the state changes
that :meth:`~graph_slam_backend.backend.odometry.intake.OdometryIntake.add` would give it, one after
the other.  It validates the whole batch vectorised
(:mod:`graph_slam_backend.validation.batch_checks`), then takes the run of messages from
the current one that are clearly on the *common path*:

* the intake is chaining normally (a keyframe exists, no fault held, no restart pending, no
  loop closure waiting, ``odometry_covariance`` ``delta`` or ``fixed``);
* the message is cleared by the vectorised checks (frames, a set stamp in order and within
  ``max_stamp_jump`` of the previous one, a valid pose, a valid covariance that needs no
  clamp) and its step from the previous message is clearly plausible (speed limits and the
  step's sigmas, with a relative margin of :data:`DECISION_MARGIN` for the last-bit
  differences between numpy's and ``math``'s functions).

Within the run the keyframe decisions are made on relative poses computed with the very
arithmetic of :mod:`~graph_slam_backend.backend.odometry.relative_pose` (so bit for bit the same),
a message near a keyframe threshold being decided by the per-message formula, and the
history grows by one append.  The first message off the
common path (a rejection, a clamp, a stamp jump, a teleport, a restart, a waiting closure,
a borderline value) goes through the per-message path, and the next run starts after it.
Keyframes wait in the store with their interval covariances, converted to information in
one batch at the flush (as on the per-message path).
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_slam_backend.backend.closures.anchoring import ClosureArrivals
from graph_slam_backend.backend.odometry.intake import OdometryIntake
from graph_slam_backend.backend.odometry.keyframing import motion_magnitude
from graph_slam_backend.backend.odometry.relative_pose import RELATIVE
from graph_slam_backend.backend.odometry.segments import (
    MIN_STEP_INTERVAL_NS,
    STEP_SIGMA_RATIO,
    step_sigmas,
)
from graph_slam_backend.backend.results import OdometryOutcome
from graph_slam_backend.geometry import group, se2
from graph_slam_backend.validation.batch_checks import (
    blocks_of,
    covariances_cleared,
    poses_cleared,
)

__all__ = ["DECISION_MARGIN", "BatchedOdometryIntake", "OdometryBatch"]

#: Relative margin by which a vectorised decision must clear its threshold; nearer ones go
#: through the per-message formula.
DECISION_MARGIN = 1e-9
_BELOW = 1.0 - DECISION_MARGIN
#: Rows tested for the next keyframe at once (a window, then the next: linear in the run):
#: twice the rows to the last keyframe found, at least the first, at most the second.
_KEYFRAME_WINDOW = (32, 256)


@dataclass
class OdometryBatch:
    """A batch of odometry messages, as arrays, with what does not depend on the state.

    Attributes
    ----------
    stamps
        ``(N,)`` int64 stamps (ns).
    poses7, covariances
        The messages as given: ``(N, 7)`` and ``(N, 36)`` (``None``: every covariance
        unknown).
    frame_ids, child_frame_ids
        Per message, or ``None`` (not checked).
    cleared
        ``(N,)``: frames, stamp set, pose and covariance clearly valid.
    poses
        ``(N, 3|7)`` internal poses (meaningful where cleared).
    blocks
        ``(N, d, d)`` covariance blocks, or ``None`` when not used (``fixed`` mode).
    """

    stamps: np.ndarray
    poses7: np.ndarray
    covariances: np.ndarray | None
    frame_ids: Sequence[str | None] | None
    child_frame_ids: Sequence[str | None] | None
    cleared: np.ndarray
    poses: np.ndarray
    blocks: np.ndarray | None

    def rows(self, start: int, stop: int) -> OdometryBatch:
        """Messages ``start .. stop - 1`` (views of the arrays; the checks are row-wise)."""
        def part(values: Any) -> Any:
            return None if values is None else values[start:stop]

        return OdometryBatch(self.stamps[start:stop], self.poses7[start:stop],
                             part(self.covariances), part(self.frame_ids),
                             part(self.child_frame_ids), self.cleared[start:stop],
                             self.poses[start:stop], part(self.blocks))

    def message(self, i: int) -> tuple:
        """Message ``i`` as :meth:`OdometryIntake.add` takes it."""
        cov = None if self.covariances is None else self.covariances[i]
        frame = None if self.frame_ids is None else self.frame_ids[i]
        child = None if self.child_frame_ids is None else self.child_frame_ids[i]
        return int(self.stamps[i]), self.poses7[i], cov, frame, child


def internal_poses(poses7: np.ndarray, dim: int) -> np.ndarray:
    """Return the internal poses of ROS poses (the arithmetic of ``INTERNAL_POSE``)."""
    qx, qy, qz, qw = poses7[:, 3], poses7[:, 4], poses7[:, 5], poses7[:, 6]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if dim == 2:
            return np.column_stack([poses7[:, 0], poses7[:, 1],
                                    se2.yaws_of_quaternions(poses7[:, 3:7])])
        n = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        return np.column_stack([poses7[:, :3], qx / n, qy / n, qz / n, qw / n])


def relative_poses(poses: np.ndarray, ref: Any, dim: int) -> np.ndarray:
    """``between(O_ref, O)`` of many poses: ``RELATIVE`` itself, applied to the columns.

    The same arithmetic element by element (so bit for bit the per-message result); ``ref``
    is a reference tuple (``REFERENCE``) of floats, or of arrays broadcasting against the
    poses (one reference per pose).
    """
    return np.ascontiguousarray(RELATIVE[dim](list(poses.T), ref).T)


def references(poses: np.ndarray, dim: int) -> tuple:
    """Return ``REFERENCE`` of many poses, as arrays (numpy's cos/sin: for decisions only)."""
    if dim == 2:
        return np.cos(poses[:, 2]), np.sin(poses[:, 2]), poses[:, 0], poses[:, 1], poses[:, 2]
    return (poses[:, 0], poses[:, 1], poses[:, 2], -poses[:, 3], -poses[:, 4], -poses[:, 5],
            poses[:, 6])


def magnitudes(rel: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Return translation lengths and rotation angles of relative poses (``motion_magnitude``)."""
    if dim == 2:
        return np.hypot(rel[:, 0], rel[:, 1]), np.abs(rel[:, 2])
    distance = np.sqrt((rel[:, :3] ** 2).sum(axis=1))
    vector = np.sqrt((rel[:, 3:6] ** 2).sum(axis=1))
    return distance, 2.0 * np.arctan2(vector, np.abs(rel[:, 6]))


def _sigmas(distance: np.ndarray, angle: np.ndarray, blocks: np.ndarray, dim: int) -> np.ndarray:
    """:func:`~.segments.step_sigmas` of many steps (approximately: for decisions)."""
    diagonal = blocks.diagonal(0, -2, -1)
    split = 2 if dim == 2 else 3
    out = np.zeros(distance.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        for size, trace in ((distance, diagonal[:, :split].sum(axis=1)),
                            (angle, diagonal[:, split:].sum(axis=1))):
            out = np.maximum(out, np.where(trace > 0.0, size / np.sqrt(trace), 0.0))
    return out


def _first_false(flags: np.ndarray) -> int:
    """Index of the first false entry of a non-empty boolean array (its length: none)."""
    first = int(flags.argmin())
    return first if not flags[first] else flags.shape[0]


class BatchedOdometryIntake(OdometryIntake):
    """The odometry intake with the batched path (see the module docstring)."""

    def prepare(self, stamps: Any, poses7: Any, covariances: Any,
                frame_ids: Sequence[str | None] | None,
                child_frame_ids: Sequence[str | None] | None) -> OdometryBatch:
        """Arrays of a batch and the checks that do not depend on the state."""
        cfg = self.config
        t = np.asarray(stamps, dtype=np.int64).reshape(-1)
        p7 = np.asarray(poses7, dtype=float).reshape(t.shape[0], 7)
        cov = None if covariances is None else np.asarray(covariances, dtype=float).reshape(
            t.shape[0], 36)
        ok = (t > 0) & poses_cleared(p7, cfg.max_translation)
        for names, wanted in ((frame_ids, cfg.odom_frame), (child_frame_ids, cfg.base_frame)):
            if names is not None:
                ok &= np.array([f is None or f == wanted for f in names], dtype=bool)
        blocks = None
        if cfg.odometry_covariance != "fixed":
            if cov is None:
                ok[:] = False
            else:
                blocks = blocks_of(cov, self.dim)
                ok &= covariances_cleared(cov, blocks, self._limits.max_variance)
        return OdometryBatch(t, p7, cov, frame_ids, child_frame_ids, ok,
                             internal_poses(p7, self.dim), blocks)

    def on_common_path(self) -> bool:
        """Whether the intake's state lets a run be taken in bulk."""
        return (self._held is None and not self._restart_pending
                and self.last_stamp is not None and self._store.newest_stamp is not None
                and self.config.odometry_covariance in ("delta", "fixed"))

    def add_batch(self, batch: OdometryBatch, per_message: Callable[[int], OdometryOutcome],
                  can_batch: Callable[[], bool],
                  closures: ClosureArrivals | None = None) -> list[OdometryOutcome]:
        """Take every message of ``batch``, in order (see the module docstring).

        Parameters
        ----------
        batch
            From :meth:`prepare`.
        per_message
            Takes message ``i`` through the per-message path (the facade's, with the
            closure queue).
        can_batch
            Whether the caller's state allows a run now (no closure waiting).
        closures
            Loop closures that arrived among the messages (see :class:`ClosureArrivals`),
            each taken at the state of its arrival: inside a run when it goes into the graph
            or is rejected at once, else the run ends before it.
        """
        n = batch.stamps.shape[0]
        outcomes: list[OdometryOutcome] = []
        i = 0
        while i < n:
            if closures is not None:
                closures.take_until(i, self.last_stamp)
            taken = self._take_run(batch, i, closures) if can_batch() and \
                self.on_common_path() else []
            outcomes.extend(taken)
            i += len(taken)
            if i < n:
                if closures is not None and taken:
                    closures.take_until(i, self.last_stamp)
                outcomes.append(per_message(i))
                i += 1
        if closures is not None:
            closures.take_until(n, self.last_stamp)
        return outcomes

    # ----------------------------------------------------------------- one run
    def _run_length(self, batch: OdometryBatch, i: int) -> int:
        """How many messages from ``i`` are cleared and in order, with plausible steps."""
        t, jump = batch.stamps[i:], self._faults.max_jump_ns
        gaps = np.empty_like(t)  # np.diff(t, prepend=self.last_stamp)
        gaps[0] = t[0] - self.last_stamp
        np.subtract(t[1:], t[:-1], out=gaps[1:])
        ok = batch.cleared[i:] & (gaps > 0) & (gaps <= jump)
        stop = _first_false(ok)
        if stop == 0:
            return 0
        poses = batch.poses[i:i + stop]
        previous = np.concatenate([self.last_pose[None], poses[:-1]])
        step = relative_poses(poses, references(previous, self.dim), self.dim)
        distance, angle = magnitudes(step, self.dim)
        f = self._faults
        seconds = np.maximum(gaps[:stop], MIN_STEP_INTERVAL_NS) * 1e-9
        plausible = (distance <= f.max_linear_speed * seconds * _BELOW) & (
            angle <= f.max_angular_speed * seconds * _BELOW)
        if batch.blocks is not None:
            sigmas = _sigmas(distance, angle, batch.blocks[i:i + stop], self.dim)
            before = np.concatenate([[np.nan if self._last_sigmas is None else self._last_sigmas],
                                     sigmas[:-1]])
            inlier = (sigmas <= f.max_step_mahalanobis * _BELOW) | np.isnan(before) | (
                sigmas <= STEP_SIGMA_RATIO * before * _BELOW)
            plausible &= inlier
        return _first_false(plausible)

    def _take_run(self, batch: OdometryBatch, i: int,
                  closures: ClosureArrivals | None = None) -> list[OdometryOutcome]:
        """Take the run of common-path messages from ``i``; return their outcomes.

        ``closures`` arriving inside the run go in between its messages (the keyframes made
        before each and the history up to it already in place); the run ends before the
        first one that may wait in the queue (:meth:`ClosureArrivals.run_stop`).
        """
        count = self._run_length(batch, i)
        if count == 0:
            return []
        plan = self._plan(batch, i, i + count)
        if closures is not None:
            stop = closures.run_stop(batch.stamps, i, i + count, [i + e for e in plan[0]],
                                     self._store.newest_stamp)
            if stop < i + count:
                count = stop - i
                plan = self._plan_prefix(plan, batch, i, count)
        end = i + count
        made = self._commit_chain(batch, i, end, plan)
        outcomes = [OdometryOutcome(True) for _ in range(count)]
        if closures is None or not closures.inside(i, end):
            indices = self._store_keyframes(made)
            self._history.extend(batch.stamps[i:end], batch.poses[i:end])
        else:
            indices = self._interleave(batch, i, end, made, closures)
        for index, q in zip(indices, made, strict=True):
            outcomes[q[0] - i].keyframe = index
        last = end - 1
        block = None if batch.blocks is None else batch.blocks[last]
        previous = self._last_ref if count == 1 else self._reference(
            batch.poses[last - 1].tolist())
        self.last_stamp = int(batch.stamps[last])
        self.last_pose = batch.poses[last].copy()
        self.last_cov_block = None if block is None else block.copy()
        self._last_ref = self._reference(self.last_pose.tolist())
        self._last_sigmas = None if block is None else step_sigmas(
            *motion_magnitude(self._relative(self.last_pose.tolist(), previous), self.dim),
            block, self.dim)
        self._step_sigmas = None
        self._counts["odometry_received"] += count
        self._counts["odometry_accepted"] += count
        return outcomes

    def _interleave(self, batch: OdometryBatch, i: int, end: int, made: list[tuple],
                    closures: ClosureArrivals) -> list[int]:
        """Store the run's keyframes and history with its closures in arrival order.

        With ``closures.plan`` and an uncapped history, the history takes the whole run
        first (a closure inside it reads only stamps it covers: the same poses) and the
        closures are planned at once (:mod:`.closure_batch`).
        """
        planned = closures.plan is not None and not self._history.capped
        if planned:
            self._history.extend(batch.stamps[i:end], batch.poses[i:end])
            inside = closures.inside_run(i, end)
            rows = [m[0] for m in made]
            size = self._store.size
            sizes = [size + bisect.bisect_left(rows, closures.positions[c]) for c in inside]
            covered = [int(batch.stamps[closures.positions[c] - 1]) for c in inside]
            stamps = np.concatenate([self._store.stamps.view(),
                                     np.array([m[1] for m in made], dtype=np.int64)])
            odometry = np.concatenate([self._store.odometry.view(),
                                       np.array([m[2] for m in made]).reshape(
                                           len(made), batch.poses.shape[1])])
            plans = closures.plan(inside, covered, sizes, stamps, odometry)
            closures.planned = {c: p for c, p in zip(inside, plans, strict=True)
                                if p is not None}
        indices: list[int] = []
        k = 0
        done = i
        for position in closures.positions_inside(i, end):
            while k < len(made) and made[k][0] < position:
                k += 1
            indices.extend(self._store_keyframes(made[len(indices):k]))
            if not planned:
                self._history.extend(batch.stamps[done:position], batch.poses[done:position])
                done = position
            closures.take_until(position, int(batch.stamps[position - 1]))
        indices.extend(self._store_keyframes(made[len(indices):]))
        if not planned:
            self._history.extend(batch.stamps[done:end], batch.poses[done:end])
        return indices

    def _plan(self, batch: OdometryBatch, i: int, end: int) -> tuple:
        """Find the keyframes among messages ``i .. end - 1`` (nothing changes yet).

        Returns ``(ends, rel, kf_rel, kf_ref)``: the keyframe rows (from ``i``), every
        message's pose relative to its interval's keyframe, and the interval state after
        the last message (what :meth:`_commit_chain` sets; the decisions of
        :meth:`OdometryIntake._advance`).
        """
        policy, dim = self._policy, self.dim
        newest = self._store.newest_stamp
        kf_ref, kf_rel = self._kf_ref, self.rel
        ends: list[int] = []
        relatives: list[np.ndarray] = []
        s, window = i, _KEYFRAME_WINDOW[0]
        while s < end:
            # a window at a time: the next keyframe is usually near, and every row is
            # computed on its own, so a window of any size gives the rows' values bit for bit
            stop = min(end, s + window)
            rel = relative_poses(batch.poses[s:stop], kf_ref, dim)
            distance, angle = magnitudes(rel, dim)
            elapsed = batch.stamps[s:stop] - newest
            maybe = (distance >= policy.distance * _BELOW) | (angle >= policy.angle * _BELOW)
            if policy.time_ns > 0:
                maybe |= elapsed >= policy.time_ns
            found = next((int(q) for q in np.flatnonzero(maybe) if policy.is_keyframe(
                *motion_magnitude(rel[q], dim), int(elapsed[q]))), None)
            if found is None:
                relatives.append(rel)
                kf_rel = rel[-1].copy()
                s, window = stop, min(2 * window, _KEYFRAME_WINDOW[1])
                continue
            window = min(max(2 * (found + 1), _KEYFRAME_WINDOW[0]), _KEYFRAME_WINDOW[1])
            relatives.append(rel[:found + 1])
            q = s + found
            ends.append(q - i)
            kf_rel = group(dim).identity()
            kf_ref = self._reference(batch.poses[q].tolist())
            newest = int(batch.stamps[q])
            s = q + 1
        rel = relatives[0] if len(relatives) == 1 else np.concatenate(relatives)
        return ends, rel, kf_rel, kf_ref

    def _plan_prefix(self, plan: tuple, batch: OdometryBatch, i: int, count: int) -> tuple:
        """Cut a :meth:`_plan` down to its first ``count`` messages (what planning them gives)."""
        ends = [e for e in plan[0] if e < count]
        rel = plan[1][:count]
        if ends and ends[-1] == count - 1:
            kf_rel = group(self.dim).identity()
        else:
            kf_rel = rel[-1].copy()
        kf_ref = self._reference(batch.poses[i + ends[-1]].tolist()) if ends else self._kf_ref
        return ends, rel, kf_rel, kf_ref

    def _commit_chain(self, batch: OdometryBatch, i: int, end: int, plan: tuple) -> list[tuple]:
        """Account for messages ``i .. end - 1`` in the interval; return the keyframes made.

        Each keyframe as ``(message, stamp, pose, relative, covariance, defaulted)``; the
        interval restarts at each (as :meth:`OdometryIntake._advance` does), its covariances
        computed for the whole run at once (:meth:`IntervalCovariance.add_run`).
        """
        ends, rel, self.rel, self._kf_ref = plan
        blocks = None if batch.blocks is None else batch.blocks[i:end]
        covs = self.interval.add_run(rel, blocks, ends)
        return [(i + e, int(batch.stamps[i + e]), batch.poses[i + e], rel[e], cov, defaulted)
                for e, (cov, defaulted) in zip(ends, covs, strict=True)]

    def _store_keyframes(self, made: list[tuple]) -> list[int]:
        """Add the run's keyframes to the store (information converted at the flush)."""
        indices = []
        for _, stamp, pose, rel, cov, defaulted in made:
            if defaulted:
                self._counters.count("odometry_default_covariance")
            indices.append(self._store.add_with_covariance(stamp, pose, rel, cov))
        if made:
            self._counters.count("keyframes", len(made))
        return indices
