"""Offline replay of a bag through the back-end, as the live node would process it.

``replay BAG [--params config/backend.yaml] [--out OUT_DIR] [--quiet]``, also
``python -m graph_slam_backend.replay`` and ``ros2 run graph_slam_backend replay``.

No DDS, no threads, deterministic.  The loop runs on the node's driver,
:class:`~graph_slam_backend.session.driver.Session` (what a message, a rejected message or
a timer tick triggers, output coalescing, counters), on bag time.  The odometry and
loop-closure messages (topics from the parameters file, ``odometry_topic`` /
``loop_closure_topic`` if it has them, else ``odometry`` / ``loop_closure``) go in
recorded (log time) order into the very :class:`~graph_slam_backend.backend.facade.Backend`
the node uses, built from the same parameters file
(:func:`graph_slam_backend.params.parameters_file.load_config`).  The node's optimization timer is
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
  odometry stamp), transient local, and the same transform on ``/tf``;
* ``graph_markers`` (``visualization_msgs/MarkerArray``) with every ``optimized_path``.

The path and the markers hold every keyframe: they are recorded after optimizations, within
a byte budget (``--path-budget``, default 1: at most about as many bytes as the input), so
that the output bag grows linearly with the duration; ``--path-on-keyframes`` records them
whenever the node publishes them (see :mod:`~graph_slam_backend.bags.replay.replay_outputs`).

After the last message one final optimization runs (always, as the node's ``~/optimize``
service does, if the graph has edges) and the outputs are published once more.

Outputs in ``OUT_DIR`` (default ``replay_output/<bag name>``):

* ``output_bag/``: rosbag2 (MCAP, zstd chunks) bag with every input topic (raw copies,
  same record times and QoS, names made absolute) plus the outputs;
* ``graph.g2o``: the final graph; ``trajectory.tum``: the optimized keyframes
  (``stamp_s x y z qx qy qz qw``, map frame); ``odometry.tum``: their raw odometry poses;
  ``ground_truth.tum``: the ground truth at the keyframe stamps (when the bag has it);
* ``trajectory.png``: before/after optimization with the loop closures;
* ``summary.json``: messages read, keyframes, closures accepted / rejected with the
  back-end's reasons, optimization runs, final chi2, timing, and ATE / RPE against ground
  truth when the bag has it (``ground_truth`` topic: ``nav_msgs/Path`` (the last one) or a
  ``PoseStamped`` / ``PoseWithCovarianceStamped`` / ``Odometry`` stream).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from graph_slam_backend.backend import Backend, OptimizationSummary
from graph_slam_backend.bags.replay.replay_files import (
    png_worker,
    prepare_out_dir,
    write_files,
    write_tum,
)
from graph_slam_backend.bags.replay.replay_inputs import (
    NoInputMessagesError,
    OdometryRun,
    input_topics,
    stretch_slots,
    stretches,
)
from graph_slam_backend.bags.replay.replay_outputs import GraphRecording, _Outputs, open_output_bag
from graph_slam_backend.bags.replay.replay_params import ReplayTopics, load_parameters
from graph_slam_backend.bags.replay.replay_summary import RunRecord, build_summary
from graph_slam_backend.bags.replay.replay_truth import accuracy, read_ground_truth
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import (
    LOOP_CLOSURE,
    ODOMETRY,
    PUBLISH_MIN_INTERVAL_S,
    Session,
    SessionConfig,
)
from graph_slam_backend.session.replay_feed import (
    paced_inputs_batch,
    paced_odometry_batch,
    per_message_poses,
)
from graph_slam_backend.validation.reasons import Reason

__all__ = [
    "PUBLISH_MIN_INTERVAL_S",
    "NoInputMessagesError",
    "ReplayOptions",
    "ReplayResult",
    "ReplayTopics",
    "load_parameters",
    "replay",
    "write_tum",
]

LOG = logging.getLogger("graph_slam_backend.bags.replay")
NS = 1_000_000_000
_PROGRESS_DELAY_S = 3.0  # the progress bar appears once the messages have taken this long
_PROGRESS_STEP = 1024  # messages between two updates of the bar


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
        Force the progress bar (tqdm, on stderr, over the messages read) on or off; ``None``:
        unless ``quiet``, once the messages took a few seconds (:data:`_PROGRESS_DELAY_S`).
    final_optimization
        Run the final optimization after the last message.
    outputs
        ``'node'``: record the outputs when the node publishes them (after every
        optimization, and after new keyframes / closures / odometry, coalesced to one per
        50 ms of bag time); ``'optimizations'``: only after optimizations (smaller bags).
    path_on_keyframes, path_budget
        When ``optimized_path`` and ``graph_markers`` are recorded
        (:class:`~graph_slam_backend.bags.replay.replay_outputs.GraphRecording`): by default after
        optimizations, within ``path_budget`` times the input bytes; ``path_on_keyframes``:
        whenever the node publishes them (the bag grows with the square of the duration).
    compression
        Chunk compression of the output bag (``'zstd'``, or ``None``).
    png_worker
        Draw the PNG in a child process started with the replay
        (:class:`~graph_slam_backend.eval.plot_worker.PlotWorker`: matplotlib's import and the
        drawing overlap the replay); ``False``: in this process, at the end.  Same file.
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
    path_on_keyframes: bool = False
    path_budget: float = 1.0
    compression: str | None = "zstd"
    png_worker: bool = True

    def __post_init__(self) -> None:
        if self.outputs not in ("node", "optimizations"):
            raise ValueError(f"outputs must be 'node' or 'optimizations', got {self.outputs!r}")
        self.recording = GraphRecording(self.path_on_keyframes, self.path_budget)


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
    ground_truth_at_keyframes
        ``(stamps (M,), poses7 (M, 7))``: the ground truth interpolated at the keyframe
        stamps inside its time range (what the ATE compares), or ``None``.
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
    ground_truth_at_keyframes: tuple[np.ndarray, np.ndarray] | None = None


# ----------------------------------------------------------------------------- replay
class _Run:
    """One replay: the session on bag time, the recorder, what was read and how long it took."""

    def __init__(self, config: BackendConfig, opts: ReplayOptions, record: RunRecord) -> None:
        from msg_adapters import parse_frame_id_stamp

        self.opts = opts
        self.record = record
        self.session = Session(Backend(config), parse_frame_id_stamp,
                               SessionConfig(outputs_on_input=opts.outputs == "node"))
        self.outputs: _Outputs | None = None
        self.gt_messages: list[tuple[str, bytes]] = []
        self.timing = {"optimize": 0.0, "outputs": 0.0}
        self.last_log: int | None = None
        self._parse = parse_frame_id_stamp  # closures join the runs unless poses per message
        self._in_run = not per_message_poses(self.session)

    def publish(self, now_ns: int, optimized: bool = False, final: bool = False) -> None:
        """Record the pending outputs at ``now_ns`` (bag time), as the node publishes them."""
        t0 = time.perf_counter()
        due = self.session.take_outputs()
        self.outputs.publish(now_ns, due.graph, due.pose, optimized, final)
        self.session.published(now_ns)
        self.timing["outputs"] += time.perf_counter() - t0

    def optimize(self, now_ns: int, force: bool = False) -> None:
        """Optimize if due (``force``: the final run); the node publishes after every run."""
        t0 = time.perf_counter()
        summary = self.session.optimize_now(force)
        self.timing["optimize"] += time.perf_counter() - t0
        if summary is not None:
            self.record.optimizations.append(summary)
            self.publish(now_ns, optimized=True, final=force)

    def feed(self, reader: Any, wanted: list[str] | None, writer: Any, copied: dict[str, str],
             bar: Any) -> None:
        """Every message of the bag, in log-time order, through the session.

        The bag is read in stretches (:func:`~.replay_inputs.stretches`), their inputs decoded and
        their odometry prepared at once (:class:`~.replay_inputs.OdometryRun`); then each
        message in turn.  Odometry goes in runs (:mod:`~graph_slam_backend.session.replay_feed`)
        with the loop closures among them, between the other events (a timer tick, an
        undecodable message, an unknown covariance, the end of the stretch), each message's
        outputs taken after it and recorded after the run.  The outputs read the back-end
        only when an output bag is written: then, with ``--outputs node``, one at a time.
        """
        names = self.record.names
        inputs = {names["odometry"]: ODOMETRY, names["loop_closure"]: LOOP_CLOSURE}
        inputs.pop(None, None)
        run = OdometryRun() if writer is None or self.opts.outputs != "node" else None
        n_read = 0
        for stretch in stretches(reader.messages(wanted)):
            decoded = self._decoded(stretch, inputs, reader.lazy_typestore, run)
            for message, slot in zip(stretch, decoded, strict=True):
                n_read += 1
                if bar is not None and n_read % _PROGRESS_STEP == 0:
                    bar.update(_PROGRESS_STEP)
                self._message(message, inputs.get(message[0]), slot, run, writer, copied)
            self._take_run(run)
        if bar is not None:
            bar.update(n_read % _PROGRESS_STEP)

    def _decoded(self, stretch: list, inputs: dict[str, str], store: Any,
                 run: OdometryRun | None) -> list:
        """Decode a stretch's inputs; load its odometry into ``run`` (:func:`.stretch_slots`)."""
        return stretch_slots(stretch, inputs, store, self.opts.fast_decode, run,
                             self.session.backend.prepare_odometry_batch)

    def _message(self, message: tuple, role: str | None, slot: Any, run: OdometryRun | None,
                 writer: Any, copied: dict[str, str]) -> None:
        """One message of the bag through the session (``slot``: from :meth:`_decoded`)."""
        topic, msgtype, log_time, data = message
        session, counts = self.session, self.record.counts
        ticks = session.timer_ticks(log_time)  # the optimization timer, on bag time
        if ticks:
            self._take_run(run)
        for tick in ticks:
            session.tick(tick)
            self.optimize(tick)
        self.last_log = log_time
        counts[topic] = counts.get(topic, 0) + 1
        self.outputs.input_bytes += len(data)
        if writer is not None and topic in copied:
            writer.write_raw(copied[topic], log_time, data)
        if role is None:
            if topic == self.record.names["ground_truth"]:
                self.gt_messages.append((msgtype, bytes(data)))
            return
        if isinstance(slot, Exception):
            self._take_run(run)
            session.reject_error(role, slot, undecodable=True)
            return
        (stamp, frame, child, pose7, cov), row = slot
        if row is not None:
            run.extend()
            return
        if role == LOOP_CLOSURE and run is not None and run.waiting and self._in_run and \
                run.join(self._parse, frame, stamp, pose7, cov, log_time):
            return
        self._take_run(run)
        if role == ODOMETRY:
            session.odometry(stamp, pose7, cov, frame, child)
        elif session.loop_closure(stamp, frame, pose7, cov).reason == \
                Reason.BAD_FRAME_ID_STAMP:
            return
        if session.outputs_due(log_time):
            self.publish(log_time)

    def _take_run(self, run: OdometryRun | None) -> None:
        """Put the waiting odometry run into the session; publish what is due after each."""
        if run is None or not run.waiting:
            return
        start, stop = run.start, run.stop
        batch, log_times = run.batch.rows(start, stop), run.log_times[start:stop]
        if run.closures:  # a closure's publication: (-1 - closure, outputs)
            _, _, taken = paced_inputs_batch(self.session, run.stamps[start:stop], batch,
                                             log_times, run.closures)
        else:
            _, taken = paced_odometry_batch(
                self.session, run.stamps[start:stop], batch.poses7, batch.covariances,
                batch.frame_ids, batch.child_frame_ids, log_times, prepared=batch)
        t0 = time.perf_counter()
        if self.outputs.writer is None:  # nothing recorded: counted only
            self.outputs.count(len(taken), sum(due.graph for _, due in taken))
        else:
            for i, due in taken:
                self.outputs.publish(log_times[i] if i >= 0 else run.closures[-1 - i][5],
                                     due.graph, due.pose)
        self.timing["outputs"] += time.perf_counter() - t0
        run.taken()

    def finish(self) -> None:
        """After the last message: the final optimization, or the pending outputs."""
        end_ns = self.last_log if self.last_log is not None else 0
        self.session.backend.end_of_input()
        if self.opts.final_optimization and self.session.backend.graph.num_edges > 0:
            self.optimize(end_ns, force=True)
        elif self.session.pending:
            self.publish(end_ns)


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
    from graph_slam_backend.bags.bag_io import BagReader

    config = config or BackendConfig()
    topics = topics or ReplayTopics()
    opts = options or ReplayOptions()
    wall_start = time.perf_counter()
    out_dir = None if opts.out_dir is None else Path(opts.out_dir)
    with png_worker(out_dir, opts) as plotter, BagReader(bag) as reader:
        names = input_topics(reader, topics, config)
        if out_dir is not None:  # only once the bag opened: no empty folder on a bad input
            prepare_out_dir(out_dir, opts.overwrite)
        run = _Run(config, opts, RunRecord(bag, params_path, topics, names,
                                           bag_warnings=list(reader.warnings),
                                           damage=reader.damage))
        writer, copied = None, {}
        if out_dir is not None and opts.write_bag:
            writer, copied = open_output_bag(out_dir / "output_bag", reader, bag, topics, config,
                                             opts.compression)
        run.outputs = _Outputs(run.session.backend, topics, writer, opts.recording)
        wanted = None if writer is not None else [n for n in names.values() if n is not None]
        bar = _progress_bar(opts, reader.count(wanted))
        try:
            run.feed(reader, wanted, writer, copied, bar)
            run.finish()
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        finally:
            if bar is not None:
                bar.close()
        t_close = time.perf_counter()
        if writer is not None:
            writer.close()
        run.timing["outputs"] += time.perf_counter() - t_close
        ground_truth = _ground_truth(run.gt_messages, reader.lazy_typestore)
        bag_duration_s = max(0, reader.end_time_ns - reader.start_time_ns) / NS
        wall_s = time.perf_counter() - wall_start
        optimize_s, output_s = run.timing["optimize"], run.timing["outputs"]
        run.record.timing = {
            "wall_s": wall_s, "optimize_s": optimize_s, "outputs_s": output_s,
            "ingest_s": max(0.0, wall_s - optimize_s - output_s),
            "bag_duration_s": bag_duration_s,
        }
        return _result(run, ground_truth, out_dir, plotter)


def _ground_truth(messages: list[tuple[str, bytes]], store: Any) -> Any:
    """:func:`read_ground_truth`, or ``None`` with a warning if a message does not decode."""
    try:
        return read_ground_truth(messages, store)
    except Exception as exc:  # a damaged ground-truth payload: no accuracy, the replay stands
        LOG.warning("ground truth not read (no accuracy computed): %s", exc)
        return None


def _progress_bar(opts: ReplayOptions, total: int) -> Any:
    """Make a tqdm bar on stderr (see :attr:`ReplayOptions.progress`), or None.

    Shown from the start when forced on; by default tqdm holds it back for
    :data:`_PROGRESS_DELAY_S` and never prints it if the messages are done by then.
    """
    show = not opts.quiet if opts.progress is None else opts.progress
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="msg", desc="replay", mininterval=0.5, file=sys.stderr,
                dynamic_ncols=True, delay=0.0 if opts.progress else _PROGRESS_DELAY_S)


def _result(run: _Run, ground_truth: Any, out_dir: Path | None, plotter: Any) -> ReplayResult:
    """Build the result and the summary; write the files when ``out_dir`` is set."""
    backend = run.session.backend
    stamps = backend.keyframe_stamps()
    optimized = backend.keyframe_poses()
    odometry = backend.keyframe_odometry_poses()
    result = ReplayResult(
        backend=backend, summary={}, keyframe_stamps_ns=stamps, optimized=optimized,
        odometry=odometry, ground_truth=ground_truth,
        optimizations=run.record.optimizations, final_path=run.outputs.final_path(),
    )
    if ground_truth is not None and stamps.size:
        run.record.accuracy, result.ground_truth_at_keyframes = accuracy(
            stamps, optimized, odometry, ground_truth, backend.dim)
    run.record.ticks = run.session.timer_ticks_seen
    run.record.published, run.record.paths = run.outputs.published, run.outputs.paths
    run.record.paths_recorded = run.outputs.paths_recorded
    result.summary = build_summary(run.session, run.record)
    if out_dir is not None:
        result.outputs = write_files(out_dir, result, run.opts, plotter)
        result.summary["outputs"] = {k: str(v) for k, v in result.outputs.items()}
        (out_dir / "summary.json").write_text(json.dumps(result.summary, indent=2) + "\n")
        result.outputs["summary"] = out_dir / "summary.json"
    return result
