"""What the node would publish, recorded by a replay (into the output bag, if any).

The output bag opens in Foxglove or RViz as a map: every topic name is absolute
(``/odometry``), ``/tf`` (``tf2_msgs/TFMessage``) carries ``map -> odom`` whenever
``map_to_odom`` is recorded (when ``publish_tf`` is set, as the node broadcasts it; beside
the input's own ``/tf`` messages, which are copied), and
``graph_markers`` (``visualization_msgs/MarkerArray``) goes with every ``optimized_path``.

Size: a path (and its markers) holds every keyframe, so recording one per node publication
grows the bag with the square of the duration.  By default (:class:`GraphRecording`) they are
recorded after an optimization only, and only while the bytes recorded for them stay within
``path_budget`` times the input bytes read so far, so the bag grows linearly at any duration;
the path after the final optimization is always recorded.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from graph_slam_backend.backend import Backend
from graph_slam_backend.bags.replay.replay_params import ReplayTopics
from graph_slam_backend.geometry import pose_to_pose7
from msg_adapters import POSE_WITH_COVARIANCE_TYPE
from msg_adapters.serialized import (
    encode_marker_array,
    encode_path,
    encode_pose_with_covariance_stamped,
    encode_tf_message,
    encode_transform_stamped,
)

__all__ = ["TF_TOPIC", "GraphRecording", "_Outputs", "absolute", "open_output_bag"]

#: The bags.replay logger (warnings of a replay come from one logger).
LOG = logging.getLogger("graph_slam_backend.bags.replay")
TF_TOPIC = "/tf"
#: ``custom_data['generator']`` of an output bag.
GENERATOR = "graph_slam_backend.bags.replay"  # a format tag: the module path it was written by


def absolute(name: str) -> str:
    """Return the absolute form of a topic name (``odometry`` -> ``/odometry``)."""
    return "/" + name.lstrip("/")


@dataclass(frozen=True)
class GraphRecording:
    """When ``optimized_path`` and ``graph_markers`` are recorded.

    Attributes
    ----------
    on_keyframes
        Whenever the node publishes them (also after new keyframes and closures): the bag
        grows with the square of the duration.  Else after optimizations only.
    path_budget
        After an optimization, record them while the bytes recorded for them are at most
        this many times the input bytes read so far (``inf``: after every optimization).
        The path after the final optimization is always recorded.
    """

    on_keyframes: bool = False
    path_budget: float = 1.0

    def __post_init__(self) -> None:
        if not self.path_budget >= 0 or math.isnan(self.path_budget):
            raise ValueError(f"path_budget must be >= 0, got {self.path_budget}")


class _Outputs:
    """Builds and records what the node publishes (into the output bag, if any)."""

    def __init__(self, backend: Backend, topics: ReplayTopics, writer: Any,
                 recording: GraphRecording | None = None) -> None:
        from msg_adapters import RosbagsTypes

        self.backend = backend
        self.topics = topics
        self.writer = writer
        self.recording = recording or GraphRecording()
        self.types = RosbagsTypes(writer.typestore) if writer is not None else None
        self._names = {"corrected_pose": absolute(topics.corrected_pose),
                       "map_to_odom": absolute(topics.map_to_odom)}
        self.last_path: tuple[np.ndarray, np.ndarray] | None = None
        self.published = 0
        self.paths = 0
        self.paths_recorded = 0
        self.path_stale = False
        self.input_bytes = 0
        self.graph_bytes = 0

    def final_path(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Return the last ``optimized_path`` the node published: ``(stamps, poses7 (N, 7))``."""
        if self.path_stale:
            b = self.backend
            self.last_path = (b.keyframe_stamps(), pose_to_pose7(b.keyframe_poses(), b.dim))
            self.path_stale = False
        return self.last_path

    def _records_graph(self, optimized: bool, final: bool) -> bool:
        """Whether a path the node publishes now goes into the bag (:class:`GraphRecording`)."""
        rec = self.recording
        if rec.on_keyframes or final:
            return True
        return optimized and self.graph_bytes <= rec.path_budget * self.input_bytes

    def count(self, published: int, graphs: int) -> None:
        """:meth:`publish` ``published`` times (``graphs`` of them with the graph), no bag."""
        self.published += published
        self.paths += graphs
        self.path_stale = self.path_stale or graphs > 0

    def publish(self, now_ns: int, graph: bool, pose: bool, optimized: bool = False,
                final: bool = False) -> None:
        """Record what the node's ``_publish(graph, pose)`` sends, at ``now_ns``.

        ``graph``: ``optimized_path`` and ``graph_markers`` (as :class:`GraphRecording`
        allows; ``optimized``: right after an optimization, ``final``: the final one);
        ``pose``: ``corrected_pose``; always ``map_to_odom`` (and ``/tf``).  Header stamps
        are the latest odometry stamp (``now_ns`` before any odometry).  Those three are
        serialized by the :mod:`msg_adapters.serialized` encoders (the bytes
        ``serialize_cdr`` gives for the :mod:`msg_adapters` builders' messages), the path
        and the markers too.
        """
        b = self.backend
        cfg = b.config
        stamp = b.last_odometry_stamp
        stamp = now_ns if stamp is None else stamp
        self.published += 1
        self.paths += bool(graph)
        if self.writer is None:  # nothing recorded: the final path is read once at the end
            self.path_stale = self.path_stale or graph
            return
        if graph:
            if self._records_graph(optimized, final):
                self._write_graph(now_ns, stamp)
            else:
                self.path_stale = True

        w, names = self.writer, self._names
        corrected = b.corrected_pose() if pose else None
        if corrected is not None:
            w.write_raw(names["corrected_pose"], now_ns, encode_pose_with_covariance_stamped(
                corrected.stamp_ns, cfg.map_frame, corrected.pose, corrected.covariance))
        transform = (stamp, cfg.map_frame, cfg.odom_frame, b.map_to_odom())
        w.write_raw(names["map_to_odom"], now_ns, encode_transform_stamped(*transform))
        if cfg.publish_tf:
            w.write_raw(TF_TOPIC, now_ns, encode_tf_message([transform]))

    def _write_graph(self, now_ns: int, stamp: int) -> None:
        """Record ``optimized_path`` and ``graph_markers`` as the node publishes them."""
        b, w, t = self.backend, self.writer, self.topics
        frame = b.config.map_frame
        stamps = b.keyframe_stamps()
        poses7 = pose_to_pose7(b.keyframe_poses(), b.dim)
        self.last_path = (stamps, poses7)
        self.path_stale = False
        path = encode_path(stamp, frame, stamps, poses7)
        w.write_raw(absolute(t.optimized_path), now_ns, path)
        seg = b.graph_segments()
        markers = encode_marker_array(self.types, stamp, frame, seg.positions, seg.odometry,
                                      seg.loops, seg.rejected)
        w.write_raw(absolute(t.graph_markers), now_ns, markers)
        self.graph_bytes += len(path) + len(markers)
        self.paths_recorded += 1


def open_output_bag(
    path: Any, reader: Any, bag: Any, topics: ReplayTopics, config: Any,
    compression: str | None = "zstd",
) -> tuple[Any, dict[str, str]]:
    """Open the output bag: every input topic (same QoS) plus the node's outputs.

    Returns
    -------
    writer
        The open :class:`~graph_slam_backend.bags.bag_io.BagWriter` (MCAP chunks compressed
        with ``compression``).
    copied
        Input topic -> its name in the output bag (absolute).  Input topics that are outputs
        (the bag came from a replay) are not copied: the replay's outputs replace them.
    """
    from graph_slam_backend.bags.bag_io import LATCHED_QOS, BagWriter

    infos = reader.topics
    writer = BagWriter(path, typestore=reader.typestore, compression=compression,
                       custom_data={"generator": GENERATOR,
                                    "source_bag": str(bag)})
    writer.open()
    outputs = [
        (absolute(topics.optimized_path), "nav_msgs/msg/Path", LATCHED_QOS),
        (absolute(topics.graph_markers), "visualization_msgs/msg/MarkerArray", LATCHED_QOS),
        (absolute(topics.corrected_pose), POSE_WITH_COVARIANCE_TYPE, None),
        (absolute(topics.map_to_odom), "geometry_msgs/msg/TransformStamped", LATCHED_QOS),
    ]
    if config.publish_tf:
        outputs.append((TF_TOPIC, "tf2_msgs/msg/TFMessage", None))
    produced = {name for name, _, _ in outputs}
    if reader.custom_data.get("generator") != GENERATOR:  # the input's own /tf is kept
        produced.discard(TF_TOPIC)
    replaced = sorted(n for n in infos if absolute(n) in produced)
    if replaced:
        LOG.warning("the bag already has %s: not copied, the replay's outputs "
                    "replace them", ", ".join(replaced))
    copied = {n: absolute(n) for n in infos if n not in replaced}
    for name, out_name in copied.items():
        writer.add_topic(out_name, infos[name].msgtype, list(infos[name].qos) or None)
    for name, msgtype, qos in outputs:
        if not writer.has_topic(name):  # /tf: shared with the input's transforms
            writer.add_topic(name, msgtype, qos)
    return writer, copied
