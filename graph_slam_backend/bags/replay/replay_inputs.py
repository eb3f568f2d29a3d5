"""A replay's inputs: its topics by role, and the odometry runs it puts into the session.

A bag with nothing to replay is refused.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from graph_slam_backend.bags.bag_io.cdr_batch import decode_poses
from graph_slam_backend.bags.replay.replay_params import ReplayTopics
from graph_slam_backend.bags.replay.replay_truth import GROUND_TRUTH_TYPES
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import ODOMETRY
from msg_adapters import ODOMETRY_TYPE, POSE_WITH_COVARIANCE_TYPE

__all__ = [
    "NoInputMessagesError",
    "OdometryRun",
    "decode_input",
    "decode_stretch",
    "input_topics",
    "stretches",
    "topics_found",
]

#: The bags.replay logger (warnings of a replay come from one logger).
LOG = logging.getLogger("graph_slam_backend.bags.replay")
ODOMETRY_TYPES = (POSE_WITH_COVARIANCE_TYPE, ODOMETRY_TYPE)


class NoInputMessagesError(ValueError):
    """The bag has no message on the odometry topic (an empty bag, or other topics only).

    Attributes
    ----------
    bag
        The bag as given.
    odometry_topic
        The odometry topic looked for.
    found
        The bag's topics: name -> ``(type, messages)``.
    """

    def __init__(self, bag: Any, odometry_topic: str, found: dict[str, tuple[str, int]],
                 damage: str = "") -> None:
        self.bag, self.odometry_topic, self.found = bag, odometry_topic, found
        listed = ", ".join(f"{name} ({msgtype}, {count} messages)"
                           for name, (msgtype, count) in sorted(found.items()))
        what = "is empty" if not any(count for _, count in found.values()) else \
            f"has no message on the odometry topic {odometry_topic!r}"
        text = f"bag {bag} {what}: nothing to replay; topics found: {listed or 'none'}"
        super().__init__(text + (f" ({damage})" if damage else ""))


def topics_found(reader: Any) -> dict[str, tuple[str, int]]:
    """Return the bag's topics: name -> ``(type, messages)``."""
    return {name: (info.msgtype, info.count) for name, info in reader.topics.items()}


def input_topics(reader: Any, topics: ReplayTopics, config: BackendConfig) -> dict:
    """Find the bag's input topics by role (``None``: absent); refuse wrong types.

    Raises
    ------
    NoInputMessagesError
        If the odometry topic is absent or has no message.
    ValueError
        If an input topic has a type its role does not accept.
    """
    infos = reader.topics
    names = {"odometry": topics.find(topics.odometry, infos),
             "loop_closure": topics.find(topics.loop_closure, infos),
             "ground_truth": topics.find(topics.ground_truth, infos)}
    odometry = names["odometry"]
    if odometry is None or infos[odometry].count == 0:
        damage = reader.damage.describe() if reader.damage is not None else ""
        raise NoInputMessagesError(reader.path, topics.odometry, topics_found(reader), damage)
    for role, allowed in (("odometry", ODOMETRY_TYPES),
                          ("loop_closure", (POSE_WITH_COVARIANCE_TYPE,)),
                          ("ground_truth", GROUND_TRUTH_TYPES)):
        name = names[role]
        if name is not None and infos[name].msgtype not in allowed:
            raise ValueError(
                f"{role.replace('_', ' ')} topic {name!r} has type {infos[name].msgtype}, "
                f"expected one of {', '.join(allowed)}"
            )
    recorded_mode = reader.custom_data.get("mode")
    if recorded_mode in ("2d", "3d") and recorded_mode != config.mode:
        LOG.warning("the bag was made for mode %r but the parameters say mode %r",
                    recorded_mode, config.mode)
    return names


#: Messages read ahead, decoded and prepared at once.
STRETCH = 1024


def stretches(messages: Iterable[Any], size: int = STRETCH) -> Iterator[list[Any]]:
    """Yield the messages in lists of ``size`` (the last one shorter)."""
    stretch = []
    for message in messages:
        stretch.append(message)
        if len(stretch) == size:
            yield stretch
            stretch = []
    if stretch:
        yield stretch


class OdometryRun:
    """The decoded odometry of a stretch of the bag, prepared at once, and the run waiting.

    :meth:`load` takes the stretch's messages and prepares them in one call (``prepare``:
    :meth:`~graph_slam_backend.backend.facade.Backend.prepare_odometry_batch`; its checks
    are row-wise, so any rows of it are what preparing those rows alone gives).  The run
    waiting to go into the session is rows ``start .. stop - 1``; the next message of the
    stretch joins it with :meth:`extend`, and :meth:`taken` starts the next run after it.
    :attr:`closures`: the loop closures that arrived among the run's messages, ``(position in
    the run, t_i, t_j, pose7, cov, log time)`` (``paced_inputs_batch``).
    """

    def __init__(self) -> None:
        self.load([], lambda *_: None)

    def load(self, decoded: list[tuple], prepare: Callable[..., Any]) -> None:
        """Take a stretch: ``(stamp, frame, child, pose7, cov, log_time)`` per message.

        Every covariance given (a message with an unknown one goes in on its own).
        """
        self.stamps: list[int] = [d[0] for d in decoded]
        self.frames: list[str | None] = [d[1] for d in decoded]
        self.children: list[str | None] = [d[2] for d in decoded]
        self.log_times: list[int] = [d[5] for d in decoded]
        self.batch = None if not decoded else prepare(
            self.stamps, np.array([d[3] for d in decoded], dtype=float).reshape(-1, 7),
            np.array([d[4] for d in decoded], dtype=float).reshape(-1, 36),
            self.frames, self.children)
        self.start = self.stop = 0
        self.closures: list[tuple] = []

    def load_columns(self, got: Any, log_times: list[int], prepare: Callable[..., Any]) -> None:
        """:meth:`load` of a stretch's odometry decoded as columns (``DecodedPoses``)."""
        self.stamps, self.frames, self.children = got.stamps, got.frames, got.children
        self.log_times = log_times
        self.batch = prepare(self.stamps, got.poses, got.covariances, self.frames,
                             self.children)
        self.start = self.stop = 0
        self.closures = []

    @property
    def waiting(self) -> bool:
        """Whether messages wait in the run."""
        return self.stop > self.start

    def extend(self) -> None:
        """Let the next message of the stretch join the run."""
        self.stop += 1

    def join(self, parse: Callable[[str], int], frame_id: str, stamp_j: int, pose7: Any,
             cov: Any, log_time: int) -> bool:
        """Let a loop closure join the waiting run; ``False`` if ``parse(frame_id)`` fails."""
        try:
            stamp_i = parse(frame_id)
        except ValueError:
            return False
        self.closures.append((self.stop - self.start, stamp_i, stamp_j, pose7, cov, log_time))
        return True

    def taken(self) -> None:
        """Mark the run as put into the session: the next one starts after it."""
        self.start = self.stop
        self.closures = []


def decode_input(data: bytes | memoryview, msgtype: str, store: Any, fast: bool) -> tuple:
    """``(stamp_ns, frame_id, child_frame_id, pose7, cov)`` of an input message.

    ``fast``: :func:`~graph_slam_backend.bags.bag_io.decode_pose_with_covariance` (the pose
    is validated by the back-end); else rosbags + the :mod:`msg_adapters` readers (the
    reference path; slower).  Raises on an undecodable or invalid message.
    """
    if fast:
        from graph_slam_backend.bags.bag_io import decode_pose_with_covariance

        return decode_pose_with_covariance(data, msgtype, store)
    from msg_adapters import odometry_to_arrays, pose_with_covariance_to_arrays

    msg = store.deserialize_cdr(data, msgtype)
    if msgtype == POSE_WITH_COVARIANCE_TYPE:
        stamp, frame, pose7, cov = pose_with_covariance_to_arrays(msg)
        return stamp, frame, None, pose7, cov
    return odometry_to_arrays(msg)


def decode_stretch(stretch: Sequence[Any], inputs: dict[str, str], store: Any,
                   fast: bool) -> list[Any]:
    """Decode the input messages of a stretch.

    Per message: ``None`` (not an input), the exception decoding raised, or the tuple of
    :func:`decode_input`.

    ``fast``: each odometry topic's messages of one type at once
    (:func:`~graph_slam_backend.bags.bag_io.cdr_batch.decode_poses`, the values of
    :func:`decode_input` on each), the others one at a time.
    """
    out: list[Any] = [None] * len(stretch)
    groups: dict[tuple[str, str], list[int]] = {}
    for k, (topic, msgtype, _, data) in enumerate(stretch):
        role = inputs.get(topic)
        if role is None:
            continue
        if fast and role == ODOMETRY:
            groups.setdefault((topic, msgtype), []).append(k)
            continue
        try:
            out[k] = decode_input(data, msgtype, store, fast)
        except Exception as exc:  # undecodable or invalid: counted, skipped
            out[k] = exc
    for (_, msgtype), where in groups.items():
        got = decode_poses([stretch[k][3] for k in where], msgtype, store)
        poses, covs = got.poses, got.covariances
        for j, k in enumerate(where):
            error = got.errors.get(j)
            out[k] = error if error is not None else (
                got.stamps[j], got.frames[j], got.children[j], poses[j], covs[j])
    return out


#: The slot value of an odometry message in the run (its values are the run's row).
IN_RUN = (None, None, None, None, None)


def stretch_slots(stretch: list, inputs: dict[str, str], store: Any, fast: bool,
                  run: OdometryRun | None, prepare: Callable[..., Any]) -> list:
    """Decode a stretch's inputs; load its odometry into ``run`` (``prepare``: its checks).

    Per message: ``None`` (not an input), the exception that decoding raised, or
    ``(decoded, row)``: ``row`` is the message's row in ``run`` (``None``: not in it, a loop
    closure or an odometry message with an unknown covariance; a message in the run may
    have :data:`IN_RUN` for ``decoded``).  When the stretch's odometry is one topic of one
    type and every message of it decodes at once (:func:`~.cdr_batch.decode_poses`), its
    columns go into ``run`` as they are; else message by message (the same values).
    """
    columns = _odometry_columns(stretch, inputs, store) if fast and run is not None else None
    if columns is not None:
        where, got = columns
        others = {topic: role for topic, role in inputs.items() if role != ODOMETRY}
        slots = [v if v is None or isinstance(v, Exception) else (v, None)
                 for v in decode_stretch(stretch, others, store, fast)]
        for row, k in enumerate(where):
            slots[k] = (IN_RUN, row)
        run.load_columns(got, [stretch[k][2] for k in where], prepare)
        return slots
    slots, rows = [], []
    values = decode_stretch(stretch, inputs, store, fast)
    for (topic, _, log_time, _), value in zip(stretch, values, strict=True):
        role = inputs.get(topic)
        if value is None or isinstance(value, Exception):  # not an input; undecodable
            slots.append(value)
            continue
        row = None
        if role == ODOMETRY and run is not None and value[4] is not None:
            row = len(rows)
            rows.append((*value, log_time))
        slots.append((value, row))
    if run is not None:
        run.load(rows, prepare)
    return slots


def _odometry_columns(stretch: list, inputs: dict[str, str], store: Any) -> tuple | None:
    """``(positions, DecodedPoses)`` of a stretch's odometry if one topic, one type, no error."""
    where = [k for k, message in enumerate(stretch) if inputs.get(message[0]) == ODOMETRY]
    if not where or len({stretch[k][:2] for k in where}) != 1 or \
            stretch[where[0]][1] not in (ODOMETRY_TYPE, POSE_WITH_COVARIANCE_TYPE):
        return None
    got = decode_poses([stretch[k][3] for k in where], stretch[where[0]][1], store)
    return None if got.errors else (where, got)
