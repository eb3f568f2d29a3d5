"""What the node would publish, recorded by a replay (into the output bag, if any)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from graph_slam_backend.backend.facade import Backend
from graph_slam_backend.bags.replay_params import ReplayTopics
from graph_slam_backend.geometry import pose_to_pose7

__all__ = ["_Outputs", "open_output_bag"]

#: The bags.replay logger (warnings of a replay come from one logger).
LOG = logging.getLogger("graph_slam_backend.bags.replay")
PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"


class _Outputs:
    """Builds and records what the node publishes (into the output bag, if any)."""

    def __init__(self, backend: Backend, topics: ReplayTopics, writer: Any) -> None:
        from msg_adapters import RosbagsTypes

        self.backend = backend
        self.topics = topics
        self.writer = writer
        self.types = RosbagsTypes(writer.typestore) if writer is not None else None
        self.last_path: tuple[np.ndarray, np.ndarray] | None = None
        self.published = 0
        self.paths = 0
        self.path_stale = False

    def final_path(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Return the last ``optimized_path`` published: ``(stamps (N,), poses7 (N, 7))``."""
        if self.path_stale:
            b = self.backend
            self.last_path = (b.keyframe_stamps(), pose_to_pose7(b.keyframe_poses(), b.dim))
            self.path_stale = False
        return self.last_path

    def publish(self, now_ns: int, graph: bool, pose: bool) -> None:
        """Record what the node's ``_publish(graph, pose)`` sends, at ``now_ns``.

        ``graph``: ``optimized_path``; ``pose``: ``corrected_pose``; always ``map_to_odom``.
        Header stamps are the latest odometry stamp (``now_ns`` before any odometry).
        """
        from graph_slam_backend.bags.bag_io import encode_path

        b = self.backend
        cfg = b.config
        stamp = b.last_odometry_stamp
        stamp = now_ns if stamp is None else stamp
        self.published += 1
        if graph:
            self.paths += 1
        if self.writer is None:  # nothing recorded: the final path is read once at the end
            self.path_stale = self.path_stale or graph
            return
        if graph:
            stamps = b.keyframe_stamps()
            poses7 = pose_to_pose7(b.keyframe_poses(), b.dim)
            self.last_path = (stamps, poses7)
            self.path_stale = False
        from msg_adapters import make_pose_with_covariance_stamped, make_transform_stamped

        w, t = self.writer, self.topics
        if graph:
            w.write_raw(t.optimized_path, now_ns, encode_path(stamp, cfg.map_frame, stamps,
                                                              poses7))
        corrected = b.corrected_pose() if pose else None
        if corrected is not None:
            w.write(t.corrected_pose, now_ns, make_pose_with_covariance_stamped(
                self.types, corrected.stamp_ns, cfg.map_frame, corrected.pose,
                corrected.covariance))
        w.write(t.map_to_odom, now_ns, make_transform_stamped(
            self.types, stamp, cfg.map_frame, cfg.odom_frame, b.map_to_odom()))



def open_output_bag(
    path: Any, reader: Any, bag: Any, topics: ReplayTopics
) -> tuple[Any, set[str]]:
    """Open the output bag: every input topic (same QoS) plus the node's three outputs.

    Returns
    -------
    writer
        The open :class:`~graph_slam_backend.bags.bag_io.BagWriter`.
    replaced
        Input topics not copied: the bag already had the outputs, the replay's replace them.
    """
    from graph_slam_backend.bags.bag_io import LATCHED_QOS, BagWriter

    infos = reader.topics
    writer = BagWriter(path, typestore=reader.typestore, custom_data={
        "generator": "graph_slam_backend.bags.replay", "source_bag": str(bag)})
    writer.open()
    produced = {topics.optimized_path, topics.corrected_pose, topics.map_to_odom}
    replaced = {n for n in infos if topics.find(n, dict.fromkeys(produced))}
    if replaced:
        LOG.warning("the bag already has %s: not copied, the replay's outputs "
                    "replace them", ", ".join(sorted(replaced)))
    for name, info in infos.items():
        if name not in replaced:
            writer.add_topic(name, info.msgtype, list(info.qos) or None)
    for name, msgtype, qos in (
        (topics.optimized_path, "nav_msgs/msg/Path", LATCHED_QOS),
        (topics.corrected_pose, PWC, None),
        (topics.map_to_odom, "geometry_msgs/msg/TransformStamped", LATCHED_QOS),
    ):
        if not writer.has_topic(name):
            writer.add_topic(name, msgtype, qos)
    return writer, replaced
