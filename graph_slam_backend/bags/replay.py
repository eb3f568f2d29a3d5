"""Offline replay of a bag through the back-end, as the live node would process it.

``replay BAG [--params config/backend.yaml] [--out OUT_DIR] [--quiet]``, also
``python -m graph_slam_backend.replay`` and ``ros2 run graph_slam_backend replay``.

No DDS, no threads, deterministic.  The odometry and loop-closure messages (topics from the
parameters file, ``odometry_topic`` / ``loop_closure_topic`` if it has them, else
``odometry`` / ``loop_closure``) go in recorded (log time) order into the very
:class:`~graph_slam_backend.backend.facade.Backend` the node uses, built from the same parameters
file (:func:`graph_slam_backend.backend.config.load_config`).  The node's optimization timer is
emulated on bag time: at every ``optimization_period`` after the first message (log time),
if the graph changed, the back-end optimizes, synchronously (what the node's worker thread
does while messages keep arriving happens here at the tick; the node's timer runs on the
steady clock, the replay's on bag time, so the two match when played at rate 1).  The
outputs are recorded with the bag time at which the node would publish them
(``--outputs node``, the default): after every optimization run, and after odometry
(``corrected_pose``, ``map_to_odom``) or new keyframes / loop closures (also
``optimized_path``), coalesced to one publication per 50 ms of bag time, as the node's
worker does.  ``--outputs optimizations`` records them after optimizations only.

* ``optimized_path`` (``nav_msgs/Path``, map frame, one pose per keyframe at its stamp;
  header stamp = the latest odometry stamp), transient local;
* ``corrected_pose`` (``geometry_msgs/PoseWithCovarianceStamped``): the latest odometry pose
  in the map frame with its covariance (:meth:`Backend.corrected_pose`);
* ``map_to_odom`` (``geometry_msgs/TransformStamped`` map -> odom, stamped with the latest
  odometry stamp), transient local.

After the last message one final optimization runs (always, as the node's ``~/optimize``
service does, if the graph has edges) and the outputs are published once more.

Outputs in ``OUT_DIR`` (default ``replay_output/<bag name>``):

* ``output_bag/``: rosbag2 (MCAP) bag with every input topic (raw copies, same record times
  and QoS) plus the three outputs;
* ``graph.g2o``: the final graph; ``trajectory.tum``: the optimized keyframes
  (``stamp_s x y z qx qy qz qw``, map frame); ``odometry.tum``: their raw odometry poses;
* ``trajectory.png``: before/after optimization with the loop closures;
* ``summary.json``: messages read, keyframes, closures accepted / rejected with the
  back-end's reasons, optimization runs, final chi2, timing, and ATE / RPE against ground
  truth when the bag has it (``ground_truth`` topic: ``nav_msgs/Path`` (the last one) or a
  ``PoseStamped`` / ``PoseWithCovarianceStamped`` / ``Odometry`` stream).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from graph_slam_backend.backend.config import BackendConfig, ConfigError, config_from_yaml_dict
from graph_slam_backend.backend.facade import Backend, OptimizationSummary
from graph_slam_backend.geometry import pose7_to_pose, pose_to_pose7
from graph_slam_backend.graph.pose_graph import EdgeKind

__all__ = [
    "ReplayOptions",
    "ReplayResult",
    "ReplayTopics",
    "load_parameters",
    "main",
    "replay",
    "write_tum",
]

LOG = logging.getLogger(__name__)
NS = 1_000_000_000
PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY_TYPES = (PWC, "nav_msgs/msg/Odometry")
GROUND_TRUTH_TYPES = (
    "nav_msgs/msg/Path",
    "geometry_msgs/msg/PoseStamped",
    PWC,
    "nav_msgs/msg/Odometry",
)
_PROGRESS_MIN_MESSAGES = 20000
#: The node coalesces keyframe- and odometry-triggered outputs to one per this interval
#: (graph_slam_backend.ros.node.PUBLISH_MIN_INTERVAL_S); the replay does so on bag time.
PUBLISH_MIN_INTERVAL_S = 0.05
_PROGRESS_STEP = 4096


@dataclass
class ReplayTopics:
    """Topic names: inputs (from the parameters) and the outputs the node publishes."""

    odometry: str = "odometry"
    loop_closure: str = "loop_closure"
    ground_truth: str = "ground_truth"
    optimized_path: str = "optimized_path"
    corrected_pose: str = "corrected_pose"
    map_to_odom: str = "map_to_odom"

    @staticmethod
    def _canonical(name: str) -> str:
        return name.lstrip("/")

    def find(self, wanted: str, available: dict) -> str | None:
        """The bag topic matching ``wanted`` with or without a leading slash."""
        for name in available:
            if self._canonical(name) == self._canonical(wanted):
                return name
        return None


@dataclass
class ReplayOptions:
    """How to replay.

    Attributes
    ----------
    out_dir
        Where to write the outputs; ``None`` writes nothing (results in memory only).
    write_bag, write_png
        Write the output bag / the PNG (when ``out_dir`` is set).
    overwrite
        Replace earlier outputs in ``out_dir``.
    quiet
        No progress bar, warnings only as errors.
    progress
        Force the progress bar on (True) or off (False); ``None``: on for long bags
        unless ``quiet``.
    final_optimization
        Run the final optimization after the last message.
    outputs
        ``'node'``: record the outputs when the node publishes them (after every
        optimization, and after new keyframes / closures / odometry, coalesced to one per
        50 ms of bag time); ``'optimizations'``: only after optimizations (smaller bags).
    fast_decode
        Decode odometry / closures with
        :func:`~graph_slam_backend.bags.bag_io.decode_pose_with_covariance` (else ``rosbags``'
        ``deserialize_cdr`` + the :mod:`msg_adapters` readers).
    """

    out_dir: Path | None = None
    write_bag: bool = True
    write_png: bool = True
    overwrite: bool = False
    quiet: bool = False
    progress: bool | None = None
    final_optimization: bool = True
    fast_decode: bool = True
    outputs: str = "node"

    def __post_init__(self) -> None:
        if self.outputs not in ("node", "optimizations"):
            raise ValueError(f"outputs must be 'node' or 'optimizations', got {self.outputs!r}")


@dataclass
class ReplayResult:
    """Everything a replay produced.

    Attributes
    ----------
    backend
        The back-end after the replay (graph, counters, keyframes).
    summary
        The ``summary.json`` content.
    keyframe_stamps_ns, optimized, odometry
        Keyframe stamps ``(N,)``, optimized poses and raw odometry poses ``(N, 3|7)``.
    ground_truth
        ``(stamps (K,), poses (K, 3|7))`` from the bag, or ``None``.
    optimizations
        Every optimization (timer ticks and the final one), in order.
    final_path
        ``(stamps (N,), poses7 (N, 7))`` of the last published ``optimized_path``.
    outputs
        Paths of the written files by name.
    """

    backend: Backend
    summary: dict
    keyframe_stamps_ns: np.ndarray
    optimized: np.ndarray
    odometry: np.ndarray
    ground_truth: tuple[np.ndarray, np.ndarray] | None
    optimizations: list[OptimizationSummary] = field(default_factory=list)
    final_path: tuple[np.ndarray, np.ndarray] | None = None
    outputs: dict[str, Path] = field(default_factory=dict)


# ----------------------------------------------------------------------------- parameters
def load_parameters(
    path: str | Path | None, node_name: str | None = None
) -> tuple[BackendConfig, ReplayTopics]:
    """Back-end configuration and topic names from a ROS 2 parameters file.

    Parameters
    ----------
    path
        The parameters YAML (``None``: defaults).
    node_name
        Node entry to read (see :func:`graph_slam_backend.backend.config.config_from_yaml_dict`).

    Notes
    -----
    Topic parameters (``odometry_topic``, ``loop_closure_topic``, ``ground_truth_topic``,
    ``optimized_path_topic``, ``corrected_pose_topic``, ``map_to_odom_topic``) are taken
    from the configuration if it declares them, else from the file's ``ros__parameters``.
    """
    topics = ReplayTopics()
    if path is None:
        return BackendConfig(), topics
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"parameters file {path}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"parameters file {path}: invalid YAML: {exc}") from exc
    names = {f"{name}_topic": name for name in topics.__dataclass_fields__}
    raw: dict[str, Any] = {}
    if isinstance(data, dict):
        for key, entry in data.items():
            if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
                if key == "/**" or node_name is None or key.strip("/").endswith(
                        node_name.strip("/")):
                    raw.update(entry["ros__parameters"])
    known = set(BackendConfig.__dataclass_fields__)
    unknown_topics = {k for k in raw if k in names and k not in known}
    if unknown_topics:  # topic parameters the config table does not declare
        stripped = {
            key: {**entry, "ros__parameters": {
                k: v for k, v in entry["ros__parameters"].items() if k not in unknown_topics
            }} if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict)
            else entry
            for key, entry in data.items()
        }
        config = config_from_yaml_dict(stripped, node_name=node_name)
    else:
        config = config_from_yaml_dict(data, node_name=node_name)
    for key, attr in names.items():
        value = getattr(config, key, None) if key in known else raw.get(key)
        if isinstance(value, str) and value:
            setattr(topics, attr, value)
    return config, topics


# ----------------------------------------------------------------------------- writing
def write_tum(path: str | Path, stamps_ns: np.ndarray, poses7: np.ndarray) -> Path:
    """Write a TUM trajectory file: ``stamp_s x y z qx qy qz qw`` per line (9 decimals)."""
    path = Path(path)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    poses = np.asarray(poses7, dtype=float)
    sec, nsec = np.divmod(stamps, NS)
    lines = [
        f"{s}.{n:09d} " + " ".join(f"{v:.9f}" for v in row)
        for s, n, row in zip(sec.tolist(), nsec.tolist(), poses.tolist(), strict=True)
    ]
    path.write_text("# stamp_s x y z qx qy qz qw\n" + "\n".join(lines) + ("\n" if lines else ""))
    return path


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
        """The last ``optimized_path`` published: ``(stamps (N,), poses7 (N, 7))``."""
        if self.path_stale:
            b = self.backend
            self.last_path = (b.keyframe_stamps(), pose_to_pose7(b.keyframe_poses(), b.dim))
            self.path_stale = False
        return self.last_path

    def publish(self, now_ns: int, graph: bool, pose: bool) -> None:
        """What the node's ``_publish(graph, pose)`` sends, recorded at ``now_ns``.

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


def _read_ground_truth(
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


def _accuracy(
    keyframe_stamps: np.ndarray,
    optimized: np.ndarray,
    odometry: np.ndarray,
    ground_truth: tuple[np.ndarray, np.ndarray],
    dim: int,
) -> tuple[dict, np.ndarray | None]:
    """ATE / RPE of the raw odometry and of the optimized keyframes against ground truth."""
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
    return out, ref


# ----------------------------------------------------------------------------- replay
def replay(
    bag: str | Path,
    config: BackendConfig | None = None,
    topics: ReplayTopics | None = None,
    options: ReplayOptions | None = None,
    params_path: str | Path | None = None,
) -> ReplayResult:
    """Replay a bag through a fresh :class:`Backend` (see the module docstring).

    Parameters
    ----------
    bag
        rosbag2 folder or ``.mcap`` file.
    config
        Back-end configuration (default: defaults).
    topics
        Topic names (default :class:`ReplayTopics`).
    options
        Outputs and behaviour (default: nothing written).
    params_path
        Recorded in the summary only.

    Returns
    -------
    ReplayResult
    """
    from graph_slam_backend.bags.bag_io import (
        LATCHED_QOS,
        BagReader,
        BagWriter,
    )
    from msg_adapters import parse_frame_id_stamp

    config = config or BackendConfig()
    topics = topics or ReplayTopics()
    opts = options or ReplayOptions()
    wall_start = time.perf_counter()
    backend = Backend(config)
    out_dir = None if opts.out_dir is None else Path(opts.out_dir)
    optimizations: list[OptimizationSummary] = []
    ticks: list[int] = []
    counts: dict[str, int] = {}
    gt_messages: list[tuple[str, bytes]] = []

    with BagReader(bag) as reader:
        if out_dir is not None:  # only once the bag opened: no empty folder on a bad path
            _prepare_out_dir(out_dir, opts.overwrite)
        infos = reader.topics
        odo_name = topics.find(topics.odometry, infos)
        loop_name = topics.find(topics.loop_closure, infos)
        gt_name = topics.find(topics.ground_truth, infos)
        for role, name, allowed in (("odometry", odo_name, ODOMETRY_TYPES),
                                    ("loop closure", loop_name, (PWC,)),
                                    ("ground truth", gt_name, GROUND_TRUTH_TYPES)):
            if name is not None and infos[name].msgtype not in allowed:
                raise ValueError(
                    f"{role} topic {name!r} has type {infos[name].msgtype}, expected one of "
                    f"{', '.join(allowed)}"
                )
        recorded_mode = reader.custom_data.get("mode")
        if recorded_mode in ("2d", "3d") and recorded_mode != config.mode:
            LOG.warning("the bag was made for mode %r but the parameters say mode %r",
                        recorded_mode, config.mode)
        if odo_name is None:
            LOG.warning("bag has no odometry topic %r (topics: %s)", topics.odometry,
                        ", ".join(sorted(infos)) or "none")
        writer = None
        replaced: set[str] = set()
        if out_dir is not None and opts.write_bag:
            writer = BagWriter(out_dir / "output_bag", typestore=reader.typestore, custom_data={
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
        outputs = _Outputs(backend, topics, writer)
        wanted = None if writer is not None else [
            n for n in (odo_name, loop_name, gt_name) if n is not None]
        total = reader.count(wanted)
        show = (not opts.quiet and total >= _PROGRESS_MIN_MESSAGES) if opts.progress is None \
            else opts.progress
        bar = None
        if show:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="msg", desc="replay", mininterval=0.5,
                       file=sys.stderr, dynamic_ncols=True)
        period_ns = max(1, int(round(config.optimization_period * NS)))
        coalesce_ns = int(round(PUBLISH_MIN_INTERVAL_S * NS))
        node_outputs = opts.outputs == "node"
        state = {"graph": False, "pose": False, "last": None}
        timing = {"optimize": 0.0, "outputs": 0.0}

        def publish(now_ns: int, graph: bool, pose: bool) -> None:
            t0 = time.perf_counter()
            outputs.publish(now_ns, graph, pose)
            state["graph"] = state["pose"] = False
            state["last"] = now_ns
            timing["outputs"] += time.perf_counter() - t0

        def optimize(now_ns: int) -> None:
            t0 = time.perf_counter()
            optimizations.append(backend.optimize_now())
            timing["optimize"] += time.perf_counter() - t0
            publish(now_ns, True, True)  # the node publishes after every optimization run

        next_tick: int | None = None
        store = reader.typestore
        add_odometry = backend.add_odometry
        add_closure = backend.add_loop_closure
        odo_type = infos[odo_name].msgtype if odo_name else PWC
        is_odometry_msg = odo_type == "nav_msgs/msg/Odometry"
        fast = opts.fast_decode
        n_read = 0
        last_log = None
        try:
            for topic, msgtype, log_time, data in reader.messages(wanted):
                n_read += 1
                if bar is not None and n_read % _PROGRESS_STEP == 0:
                    bar.update(_PROGRESS_STEP)
                if next_tick is None:
                    next_tick = log_time + period_ns
                while log_time >= next_tick:  # the optimization timer, on bag time
                    ticks.append(next_tick)
                    if backend.needs_optimization:
                        optimize(next_tick)
                    next_tick += period_ns
                last_log = log_time
                counts[topic] = counts.get(topic, 0) + 1
                if writer is not None and topic not in replaced:
                    writer.write_raw(topic, log_time, data)
                if topic == odo_name:
                    decoded = _decode(data, msgtype, store, fast, backend.count_rejected_odometry)
                    if decoded is None:
                        continue
                    stamp, frame, child, pose7, cov = decoded
                    if is_odometry_msg:
                        outcome = add_odometry(stamp, pose7, cov, frame, child)
                    else:
                        outcome = add_odometry(stamp, pose7, cov, frame)
                    if node_outputs and outcome.accepted:
                        state["pose"] = True
                        if outcome.keyframe is not None or outcome.closures_added:
                            state["graph"] = True
                elif topic == loop_name:
                    decoded = _decode(data, msgtype, store, fast, backend.count_rejected_closure)
                    if decoded is None:
                        continue
                    stamp, frame, _, pose7, cov = decoded
                    try:
                        stamp_i = parse_frame_id_stamp(frame)
                    except ValueError as exc:
                        backend.count_rejected_closure("bad_frame_id_stamp", str(exc))
                        continue
                    closure = add_closure(stamp_i, stamp, pose7, cov)
                    if node_outputs and closure.status != "queued":
                        state["graph"] = True
                elif topic == gt_name:
                    gt_messages.append((msgtype, bytes(data)))
                    continue
                else:
                    continue
                if (state["graph"] or state["pose"]) and (
                        state["last"] is None or log_time - state["last"] >= coalesce_ns):
                    publish(log_time, state["graph"], state["pose"])
            end_ns = last_log if last_log is not None else 0
            if opts.final_optimization and backend.graph.num_edges > 0:
                optimize(end_ns)
            elif state["graph"] or state["pose"]:
                publish(end_ns, state["graph"], state["pose"])
            if bar is not None:
                bar.update(n_read % _PROGRESS_STEP)
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        finally:
            if bar is not None:
                bar.close()
        optimize_s, output_s = timing["optimize"], timing["outputs"]
        t_close = time.perf_counter()
        if writer is not None:
            writer.close()
        output_s += time.perf_counter() - t_close
        ground_truth = _read_ground_truth(gt_messages, store)
        bag_duration_s = max(0, reader.end_time_ns - reader.start_time_ns) / NS

    wall_s = time.perf_counter() - wall_start
    stamps = backend.keyframe_stamps()
    optimized = backend.keyframe_poses()
    odometry = backend.keyframe_odometry_poses()
    result = ReplayResult(
        backend=backend,
        summary={},
        keyframe_stamps_ns=stamps,
        optimized=optimized,
        odometry=odometry,
        ground_truth=ground_truth,
        optimizations=optimizations,
        final_path=outputs.final_path(),
    )
    accuracy, _ = (_accuracy(stamps, optimized, odometry, ground_truth, backend.dim)
                   if ground_truth is not None and stamps.size else ({}, None))
    result.summary = _summary(
        bag, params_path, backend, topics, counts, optimizations, ticks, accuracy,
        timing={
            "wall_s": wall_s,
            "optimize_s": optimize_s,
            "outputs_s": output_s,
            "ingest_s": max(0.0, wall_s - optimize_s - output_s),
            "bag_duration_s": bag_duration_s,
        },
        names={"odometry": odo_name, "loop_closure": loop_name, "ground_truth": gt_name},
        published=outputs.published, paths=outputs.paths,
    )
    if out_dir is not None:
        result.outputs = _write_files(out_dir, result, opts)
        result.summary["outputs"] = {k: str(v) for k, v in result.outputs.items()}
        (out_dir / "summary.json").write_text(json.dumps(result.summary, indent=2) + "\n")
        result.outputs["summary"] = out_dir / "summary.json"
    return result


def _reason(exc: Exception) -> str:
    """Rejection reason of a message the readers refuse (msg_adapters' InvalidPoseError)."""
    from msg_adapters import InvalidPoseError

    return "invalid_pose" if isinstance(exc, InvalidPoseError) else "invalid_message"


def _decode(data: bytes | memoryview, msgtype: str, store: Any, fast: bool,
            count_rejected: Any) -> tuple | None:
    """Decode one input message; a message the slow path refuses is counted, ``None`` returned.

    ``count_rejected`` is the back-end's ``count_rejected_odometry`` or
    ``count_rejected_closure``.
    """
    if fast:
        from graph_slam_backend.bags.bag_io import decode_pose_with_covariance

        return decode_pose_with_covariance(data, msgtype, store)
    try:
        return _decode_slow(data, msgtype, store)
    except ValueError as exc:
        count_rejected(_reason(exc), f"undecodable message: {exc}", getattr(exc, "reason", None))
        return None


def _decode_slow(data: bytes | memoryview, msgtype: str, store: Any) -> tuple:
    """Decode with rosbags + the msg_adapters readers (the reference path; slower)."""
    from msg_adapters import odometry_to_arrays, pose_with_covariance_to_arrays

    msg = store.deserialize_cdr(data, msgtype)
    if msgtype == PWC:
        stamp, frame, pose7, cov = pose_with_covariance_to_arrays(msg)
        return stamp, frame, None, pose7, cov
    return odometry_to_arrays(msg)


def _prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    ours = ("output_bag", "graph.g2o", "trajectory.tum", "odometry.tum", "trajectory.png",
            "summary.json")
    existing = [name for name in ours if (out_dir / name).exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"{out_dir} already holds replay outputs ({', '.join(existing)}); pass "
            f"--overwrite to replace them"
        )
    for name in existing:
        target = out_dir / name
        if target.is_dir():
            shutil.rmtree(target)
        else:
            target.unlink()


def _write_files(out_dir: Path, result: ReplayResult, opts: ReplayOptions) -> dict[str, Path]:
    from graph_slam_backend.io.g2o import write_g2o

    b = result.backend
    files: dict[str, Path] = {}
    if opts.write_bag:
        files["bag"] = out_dir / "output_bag"
    write_g2o(b.graph, out_dir / "graph.g2o")
    files["g2o"] = out_dir / "graph.g2o"
    files["trajectory_tum"] = write_tum(out_dir / "trajectory.tum", result.keyframe_stamps_ns,
                                        pose_to_pose7(result.optimized, b.dim))
    files["odometry_tum"] = write_tum(out_dir / "odometry.tum", result.keyframe_stamps_ns,
                                      pose_to_pose7(result.odometry, b.dim))
    if opts.write_png:
        files["png"] = _plot(out_dir / "trajectory.png", result)
    return files


def _plot(path: Path, result: ReplayResult) -> Path:
    from graph_slam_backend.eval.plotting import plot_trajectory
    from graph_slam_backend.eval.trajectory_metrics import (
        align_trajectory,
        interpolate_reference,
    )

    b = result.backend
    g = b.graph
    loops = np.stack([g.edge_i, g.edge_j], 1)[g.edge_kind == EdgeKind.LOOP_CLOSURE]
    rejected = np.array([(k, l_) for k, l_, _ in b.rejected_closures()], dtype=np.int64)
    odometry, optimized = result.odometry, result.optimized
    truth = None
    if result.ground_truth is not None and result.keyframe_stamps_ns.size >= 2:
        gt_stamps, gt7 = result.ground_truth
        gt = pose7_to_pose(gt7, b.dim)
        mask, ref = interpolate_reference(result.keyframe_stamps_ns, gt_stamps, gt)
        if mask.sum() >= 2:  # draw everything in the ground-truth frame
            from graph_slam_backend.eval.trajectory_metrics import apply_alignment

            _, a_odo = align_trajectory(odometry[mask], ref)
            _, a_opt = align_trajectory(optimized[mask], ref)
            odometry, optimized = apply_alignment(odometry, a_odo), apply_alignment(
                optimized, a_opt)
            truth = gt[:, :2] if b.dim == 2 else gt[:, :3]
    k = 2 if b.dim == 2 else 3
    counters = b.counters
    rejected_count = sum(_reasons(counters, "closures_rejected_").values())
    title = (f"{b.num_keyframes} keyframes, {counters.get('closures_accepted', 0)} loop "
             f"closures accepted, {rejected_count} rejected")
    return plot_trajectory(path, odometry[:, :k], optimized[:, :k], loops, rejected, truth,
                           title=title)


def _reasons(counters: dict[str, int], prefix: str) -> dict[str, int]:
    return {name[len(prefix):]: v for name, v in sorted(counters.items())
            if name.startswith(prefix) and v}


def _summary(
    bag: str | Path, params_path: str | Path | None, backend: Backend, topics: ReplayTopics,
    counts: dict[str, int], optimizations: list[OptimizationSummary],
    ticks: list[int], accuracy: dict, timing: dict, names: dict, published: int, paths: int,
) -> dict:
    c = backend.counters
    odo_read = counts.get(names["odometry"], 0) if names["odometry"] else 0
    accepted_runs = [s for s in optimizations if s.accepted]
    final = optimizations[-1] if optimizations else None
    timing = dict(timing)
    timing["odometry_messages_per_s"] = odo_read / timing["wall_s"] if timing["wall_s"] else None
    timing["odometry_messages_per_s_ingest"] = (
        odo_read / timing["ingest_s"] if timing["ingest_s"] else None)
    closures_rejected = _reasons(c, "closures_rejected_")
    odometry_rejected = _reasons(c, "odometry_rejected_")
    return {
        "bag": str(bag),
        "params": None if params_path is None else str(params_path),
        "mode": backend.config.mode,
        "topics": {**names, "optimized_path": topics.optimized_path,
                   "corrected_pose": topics.corrected_pose, "map_to_odom": topics.map_to_odom},
        "messages_read": {"total": sum(counts.values()), **dict(sorted(counts.items()))},
        "odometry": {
            "received": c.get("odometry_received", 0),
            "accepted": c.get("odometry_accepted", 0),
            "rejected": sum(odometry_rejected.values()),
            "rejected_by_reason": odometry_rejected,
            "default_covariance_edges": c.get("odometry_default_covariance", 0),
        },
        "keyframes": backend.num_keyframes,
        "edges": backend.graph.num_edges,
        "closures": {
            "received": c.get("closures_received", 0),
            "accepted": c.get("closures_accepted", 0),
            "rejected": sum(closures_rejected.values()),
            "rejected_by_reason": closures_rejected,
            "queued": c.get("closures_queued", 0),
            "pending_at_end": backend.pending_closures,
            "default_covariance": c.get("closures_default_covariance", 0),
        },
        "optimization": {
            "period_s": backend.config.optimization_period,
            "timer_ticks": len(ticks),
            "runs": len(optimizations),
            "accepted": len(accepted_runs),
            "failed": c.get("optimizations_failed", 0),
            "solver_time_s": sum(s.time_ms for s in optimizations) / 1e3,
            "published": published,
            "paths_published": paths,
        },
        "final": None if final is None else {
            "status": final.status,
            "accepted": final.accepted,
            "iterations": final.iterations,
            "chi2_initial": final.chi2_initial,
            "chi2_final": final.chi2_final,
            "keyframes": final.keyframes,
            "edges": final.edges,
        },
        "accuracy": accuracy or None,
        "counters": c,
        "timing": timing,
    }


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the command."""
    parser = argparse.ArgumentParser(
        prog="replay",
        description="Replay a bag's odometry and loop closures through the back-end offline "
        "(deterministic, no DDS) and write the node's outputs, the graph, the trajectory, a "
        "PNG and a summary.",
    )
    parser.add_argument("bag", help="rosbag2 folder or .mcap file")
    parser.add_argument("--params", metavar="YAML",
                        help="ROS 2 parameters file of the node (default: built-in defaults)")
    parser.add_argument("--node-name", metavar="NAME",
                        help="node entry of the parameters file to use")
    parser.add_argument("--odometry-topic", metavar="TOPIC",
                        help="override the odometry topic (default: from the parameters, "
                             "else 'odometry')")
    parser.add_argument("--loop-closure-topic", metavar="TOPIC",
                        help="override the loop closure topic (default 'loop_closure')")
    parser.add_argument("--ground-truth-topic", metavar="TOPIC",
                        help="override the ground-truth topic (default 'ground_truth')")
    parser.add_argument("--out", metavar="OUT_DIR",
                        help="output folder (default: replay_output/<bag name>)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace outputs of an earlier replay in OUT_DIR")
    parser.add_argument("--no-bag", action="store_true", help="do not write the output bag")
    parser.add_argument("--outputs", choices=("node", "optimizations"), default="node",
                        help="record the outputs when the node publishes them (default) or "
                             "only after optimizations (smaller output bag)")
    parser.add_argument("--no-png", action="store_true", help="do not write the PNG")
    parser.add_argument("--slow-decode", action="store_true",
                        help="decode with rosbags' deserialize_cdr (reference path)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    return parser


def _print_summary(summary: dict, out_dir: Path) -> None:
    cl = summary["closures"]
    lines = [
        f"messages read: {summary['messages_read']['total']}, keyframes: {summary['keyframes']}",
        f"loop closures: {cl['accepted']} accepted, {cl['rejected']} rejected"
        + (f" ({', '.join(f'{k}: {v}' for k, v in cl['rejected_by_reason'].items())})"
           if cl["rejected_by_reason"] else ""),
        f"optimizations: {summary['optimization']['runs']}"
        + (f", final chi2 {summary['final']['chi2_final']:.6g} ({summary['final']['status']})"
           if summary["final"] else ""),
    ]
    acc = summary.get("accuracy") or {}
    if "ate_rmse_m" in acc:
        ate = acc["ate_rmse_m"]
        lines.append(f"ATE RMSE: raw odometry {ate['raw_odometry']:.4f} m, optimized "
                     f"{ate['optimized']:.4f} m")
    t = summary["timing"]
    lines.append(f"wall time {t['wall_s']:.2f} s ({t['odometry_messages_per_s'] or 0:.0f} "
                 f"odometry msg/s)")
    lines.append(f"outputs in {out_dir}")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    """Run the command; return the exit status (0 ok, 2 bad input)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING,
                        format="replay: %(levelname)s: %(message)s")
    bag = Path(args.bag)
    out_dir = Path(args.out) if args.out else Path("replay_output") / (bag.stem or "bag")
    from rosbags.rosbag2 import ReaderError, WriterError

    try:
        config, topics = load_parameters(args.params, args.node_name)
        for attr in ("odometry", "loop_closure", "ground_truth"):
            value = getattr(args, f"{attr}_topic")
            if value:
                setattr(topics, attr, value)
        result = replay(
            bag, config, topics,
            ReplayOptions(out_dir=out_dir, write_bag=not args.no_bag, write_png=not args.no_png,
                          overwrite=args.overwrite, quiet=args.quiet,
                          fast_decode=not args.slow_decode, outputs=args.outputs),
            params_path=args.params,
        )
    except (OSError, ValueError, ReaderError, WriterError) as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        _print_summary(result.summary, out_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())

