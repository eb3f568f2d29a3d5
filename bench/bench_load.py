"""Load benchmark of the ROS node: 1 kHz odometry with loop closures for a minute.

Not a test (CI never runs it).  Run from the repository root::

    .venv/bin/python bench/bench_load.py                         # 60 s at 1 kHz
    .venv/bin/python bench/bench_load.py --duration 120 --rate 2000 --json load.json
    .venv/bin/python bench/bench_load.py --param optimization_period:=0.5

The node (``python -m graph_slam_backend.node``, the code ``ros2 run graph_slam_backend
node`` runs) is a child process on its own ROS domain with localhost-only discovery.  This
process publishes ``geometry_msgs/PoseWithCovarianceStamped`` on ``odometry`` at
``--rate`` (reliable, keep last 1000: the node's own input QoS) and loop closures on
``loop_closure`` at ``--closure-rate``, for ``--duration`` seconds.

Trajectory: 2D, laps of a circle of ``--lap`` metres at ``--speed`` m/s, driving for
``--move`` s and standing still for ``--stop`` s in turn, so that keyframes
(``keyframe_distance`` ``--keyframe-distance``, default 0.025 m) come in bursts while
odometry messages keep arriving at a constant rate: memory that follows the messages and
memory that follows the keyframes can be told apart.  Each loop closure relates the
latest odometry pose to the pose one lap earlier (exact, so every closure is consistent);
stamps advance by ``1 / rate`` per message.

Every second a sampler reads the node's ``VmRSS`` (``/proc/<pid>/status``), its CPU time
(``/proc/<pid>/stat``) and its ``~/stats`` counters.  ``~/stats`` has no timings, so the
optimization times come from the node's log line per optimization (``optimized N
keyframes, E edges: I iterations, chi2 a -> b, T ms (status)``; ``T`` is the solver's
wall time, gating included).

Report (markdown on stdout; progress on stderr):

* a table every ``--table-interval`` s: odometry sent / received (``odometry_messages``:
  callbacks the node ran), intake rate in the interval, keyframes, edges, optimizations,
  RSS, node CPU;
* totals: dropped = sent - received (target 0: the node must keep up with the reliable
  keep-last-1000 input), overall intake rate, closures sent / received / accepted;
* optimization times: count, median, p95, max;
* memory: after the warm-up (the odometry history is full, ``odometry_history_size``
  messages or ``odometry_history_seconds``, and its buffer has made its last doubling,
  found by replaying the appends into the back-end's own ``OdometryHistory``), a
  least-squares fit ``RSS = a + b * keyframes`` and the RSS change over every drive and
  every stop (messages, no keyframes: the per-message growth); then a short verdict.

RSS is sampled once a second, so it includes whatever a solve or a Path message holds at
that moment (a few MiB of noise); compare runs on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from node_harness import BenchClient, isolate_ros, paced, start_node, stop_node  # noqa: E402

T0_NS = 1_000_000_000_000  # stamp of the first message: 1000 s
#: The back-end's per-optimization log line (graph_slam_backend.backend.facade.Backend).
OPTIMIZED_LINE = re.compile(
    r"optimized (\d+) keyframes, (\d+) edges: (\d+) iterations, chi2 \S+ -> \S+, "
    r"([0-9.]+) ms \((\w+)\)"
)
#: ROS 6x6 covariances, 2D block (x, y, yaw) at rows/cols (0, 1, 5).
ODOMETRY_COVARIANCE = np.diag([1e-8, 1e-8, 1e-8, 1e-10, 1e-10, 1e-9])  # per 1 ms step
CLOSURE_COVARIANCE = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])  # isotropic in (x, y)


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- trajectory
@dataclass(frozen=True)
class Trajectory:
    """Laps of a circle, alternately driving ``move_s`` and standing ``stop_s``.

    Message ``k`` has stamp ``T0_NS + k * dt_ns``; everything is a function of ``k``.
    """

    rate: float
    speed: float
    lap: float
    move_s: float
    stop_s: float

    @property
    def dt_ns(self) -> int:
        return round(1e9 / self.rate)

    @property
    def radius(self) -> float:
        return self.lap / (2.0 * math.pi)

    def time(self, k: int) -> float:
        return k * self.dt_ns * 1e-9

    def moving(self, k: int) -> bool:
        return math.fmod(self.time(k), self.move_s + self.stop_s) < self.move_s

    def arc(self, k: int) -> float:
        """Distance driven up to message ``k``."""
        cycle = self.move_s + self.stop_s
        t = self.time(k)
        n, r = divmod(t, cycle)
        return self.speed * (n * self.move_s + min(r, self.move_s))

    def index_at_arc(self, s: float) -> int:
        """The first message at which the robot has driven ``s`` (``s >= 0``)."""
        moving_time = s / self.speed
        n, r = divmod(moving_time, self.move_s)
        t = n * (self.move_s + self.stop_s) + r
        return math.ceil(t * 1e9 / self.dt_ns - 1e-6)

    def pose(self, k: int) -> tuple[float, float, float]:
        """``(x, y, yaw)`` of message ``k``: counter-clockwise, heading along the circle."""
        angle = self.arc(k) / self.radius
        yaw = math.remainder(angle, 2.0 * math.pi)
        return (self.radius * math.sin(angle), self.radius * (1.0 - math.cos(angle)), yaw)


def _between(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple:
    """``inverse(a) * b`` for 2D poses."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return (c * dx + s * dy, -s * dx + c * dy, math.remainder(b[2] - a[2], 2.0 * math.pi))


# ------------------------------------------------------------------------------ node
def read_rss_kib(pid: int) -> int | None:
    """``VmRSS`` of a process in KiB (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def read_cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process (``/proc/<pid>/stat``), in seconds."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime, stime (fields 14, 15)


@dataclass
class Sample:
    """One sampler reading."""

    t: float  # seconds since the first publish
    rss_kib: int
    cpu_s: float
    sent: int  # odometry messages published so far
    closures_sent: int
    received: int  # odometry callbacks the node ran
    keyframes: int
    edges: int
    optimizations: int
    moving: bool  # whether the robot was driving when the sample was taken


@dataclass
class Counts:
    """Publisher-side counters, shared with the sampler thread."""

    sent: int = 0
    closures_sent: int = 0
    index: int = 0  # next odometry message index


# ----------------------------------------------------------------------------- bench
class Bench(BenchClient):
    """The bench's rclpy node: two publishers, the ``~/stats`` client, an executor thread."""

    def __init__(self, process: subprocess.Popen) -> None:
        super().__init__(process, "bench_load", threaded=True)
        from geometry_msgs.msg import PoseWithCovarianceStamped

        import msg_adapters

        self.msg_adapters = msg_adapters
        self.types = msg_adapters.RclpyTypes()
        self.msg_type = PoseWithCovarianceStamped
        self.odometry = self.input_publisher("odometry")
        self.loop = self.input_publisher("loop_closure")

    def run(self, traj: Trajectory, duration: float, closure_rate: float,
            counts: Counts) -> tuple[float, float]:
        """Publish for ``duration`` s; returns ``(start_perf, start_monotonic)``.

        Paced in 1 ms ticks: at each tick, the messages due by then are sent.
        """
        msg = self.msg_type()
        msg.header.frame_id = "odom"
        msg.pose.covariance = ODOMETRY_COVARIANCE.reshape(-1).tolist()
        stamp, position, orientation = (msg.header.stamp, msg.pose.pose.position,
                                        msg.pose.pose.orientation)
        publish = self.odometry.publish
        closure_every = max(1, round(traj.rate / closure_rate)) if closure_rate > 0 else 0
        total = round(duration * traj.rate)
        start, start_monotonic = time.perf_counter(), time.monotonic()
        for k in paced(total, traj.rate, start):
            ns = T0_NS + k * traj.dt_ns
            stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)
            x, y, yaw = traj.pose(k)
            position.x, position.y = x, y
            orientation.z, orientation.w = math.sin(0.5 * yaw), math.cos(0.5 * yaw)
            publish(msg)
            counts.sent += 1
            counts.index = k + 1
            if closure_every and k % closure_every == 0 and k > 0:
                self._closure(traj, k, counts)
        return start, start_monotonic

    def _closure(self, traj: Trajectory, j: int, counts: Counts) -> None:
        """A loop closure from message ``j`` back to the same place one lap earlier."""
        s = traj.arc(j) - traj.lap
        if s < 0.0:
            return
        i = traj.index_at_arc(s)
        if i >= j:
            return
        adapters = self.msg_adapters
        rel = _between(traj.pose(i), traj.pose(j))
        closure = adapters.make_pose_with_covariance_stamped(
            self.types, T0_NS + j * traj.dt_ns,
            adapters.format_frame_id_stamp(T0_NS + i * traj.dt_ns),
            adapters.pose2d_to_pose7(np.array(rel)), CLOSURE_COVARIANCE,
        )
        self.loop.publish(closure)
        counts.closures_sent += 1


class Sampler(threading.Thread):
    """Every ``interval`` s: the node's RSS, CPU time and ``~/stats``."""

    def __init__(self, bench: Bench, counts: Counts, traj: Trajectory,
                 interval: float = 1.0) -> None:
        super().__init__(name="sampler", daemon=True)
        self.bench, self.counts, self.traj, self.interval = bench, counts, traj, interval
        self.samples: list[Sample] = []
        self.errors: list[str] = []
        self.stats_latency: list[float] = []  # seconds per ~/stats call
        self.stop = threading.Event()
        self.start_monotonic = time.monotonic()

    def take(self) -> None:
        pid = self.bench.process.pid
        t = time.monotonic() - self.start_monotonic
        sent, closures_sent, index = (self.counts.sent, self.counts.closures_sent,
                                      self.counts.index)
        rss, cpu = read_rss_kib(pid), read_cpu_seconds(pid)
        try:
            stats = self.bench.stats(timeout=max(5.0, 3 * self.interval))
        except RuntimeError as exc:
            self.errors.append(str(exc))
            return
        self.stats_latency.append(time.monotonic() - self.start_monotonic - t)
        if rss is None or cpu is None:
            return
        self.samples.append(Sample(
            t=t, rss_kib=rss, cpu_s=cpu, sent=sent,
            closures_sent=closures_sent, received=int(stats.get("odometry_messages", 0)),
            keyframes=int(stats["keyframes"]), edges=int(stats["edges"]),
            optimizations=int(stats.get("optimizations", 0)),
            moving=self.traj.moving(max(index - 1, 0)),
        ))

    def run(self) -> None:
        next_at = self.start_monotonic
        while not self.stop.is_set():
            self.take()
            next_at += self.interval
            self.stop.wait(max(0.0, next_at - time.monotonic()))


# ---------------------------------------------------------------------------- analysis
@dataclass
class MemoryWindow:
    """The RSS change over one run of samples taken while driving, or while stopped."""

    moving: bool
    from_s: float
    to_s: float
    rss_mib: float
    keyframes: int
    messages: int


@dataclass
class MemoryFit:
    """Memory after the warm-up: ``RSS = a + b * keyframes`` and per-window changes."""

    samples: int
    from_s: float
    bytes_per_keyframe: float  # b
    r2: float
    growth_mib: float  # RSS change over the window
    keyframes_added: int
    messages_added: int
    windows: list[MemoryWindow] = field(default_factory=list)

    @property
    def stops(self) -> list[MemoryWindow]:
        """Windows standing still: odometry messages arrive, no keyframe is made."""
        return [w for w in self.windows if not w.moving and w.keyframes == 0]

    @property
    def bytes_per_message_when_stopped(self) -> float:
        messages = sum(w.messages for w in self.stops)
        return sum(w.rss_mib for w in self.stops) * 2**20 / messages if messages else math.nan


def history_settled_after(config: Any, rate: float, messages: int) -> int:
    """Message count after which the odometry history buffer never grows again.

    Replays ``messages`` appends at ``rate`` into the back-end's own
    :class:`~graph_slam_backend.backend.odometry_history.OdometryHistory` (bounded by
    ``odometry_history_size`` and ``odometry_history_seconds``; its buffer doubles a few
    times before it settles) and returns the index of the last reallocation.
    """
    from graph_slam_backend.backend.odometry_history import OdometryHistory

    age = config.odometry_history_seconds
    history = OdometryHistory(3, config.odometry_history_size,
                              None if math.isinf(age) else round(age * 1e9))
    dt_ns = round(1e9 / rate)
    pose = np.zeros(3)
    last, capacity = 0, history._stamps.shape[0]
    for k in range(messages):
        history.append(T0_NS + k * dt_ns, pose)
        if history._stamps.shape[0] != capacity:
            capacity, last = history._stamps.shape[0], k
    return last


def fit_memory(samples: list[Sample], warmup_s: float) -> MemoryFit | None:
    window = [s for s in samples if s.t >= warmup_s]
    if len(window) < 5:
        return None
    rss = np.array([s.rss_kib * 1024.0 for s in window])
    kf = np.array([s.keyframes for s in window], dtype=float)
    design = np.column_stack([np.ones_like(kf), kf])
    coef, *_ = np.linalg.lstsq(design, rss, rcond=None)
    residual = rss - design @ coef
    total = float(((rss - rss.mean()) ** 2).sum())
    r2 = 1.0 - float((residual**2).sum()) / total if total > 0 else math.nan
    windows: list[MemoryWindow] = []
    run: list[Sample] = []
    for s in [*window, None]:
        if s is not None and (not run or s.moving == run[0].moving):
            run.append(s)
            continue
        if len(run) >= 2:
            windows.append(MemoryWindow(
                moving=run[0].moving, from_s=run[0].t, to_s=run[-1].t,
                rss_mib=(run[-1].rss_kib - run[0].rss_kib) / 1024.0,
                keyframes=run[-1].keyframes - run[0].keyframes,
                messages=run[-1].received - run[0].received,
            ))
        run = [s] if s is not None else []
    return MemoryFit(
        samples=len(window), from_s=window[0].t, bytes_per_keyframe=float(coef[1]), r2=r2,
        growth_mib=(window[-1].rss_kib - window[0].rss_kib) / 1024.0,
        keyframes_added=window[-1].keyframes - window[0].keyframes,
        messages_added=window[-1].received - window[0].received, windows=windows,
    )


def parse_optimizations(log_text: str) -> list[dict[str, Any]]:
    out = []
    for m in OPTIMIZED_LINE.finditer(log_text):
        out.append({"keyframes": int(m[1]), "edges": int(m[2]), "iterations": int(m[3]),
                    "time_ms": float(m[4]), "status": m[5]})
    return out


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def table(samples: list[Sample], every: float) -> str:
    lines = [
        "| t [s] | sent | received | intake [Hz] | keyframes | edges | optimizations "
        "| RSS [MiB] | node CPU [%] | robot |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---|",
    ]
    previous: Sample | None = None
    next_t = 0.0
    for s in samples:
        if s.t + 1e-6 < next_t and s is not samples[-1]:
            continue
        next_t = s.t + every - 0.5
        if previous is None:
            rate, cpu = math.nan, math.nan
        else:
            dt = s.t - previous.t
            rate = (s.received - previous.received) / dt if dt > 0 else math.nan
            cpu = 100.0 * (s.cpu_s - previous.cpu_s) / dt if dt > 0 else math.nan
        lines.append(
            f"| {s.t:.0f} | {s.sent} | {s.received} | {rate:.0f} | {s.keyframes} | {s.edges} "
            f"| {s.optimizations} | {s.rss_kib / 1024.0:.1f} | {cpu:.0f} "
            f"| {'driving' if s.moving else 'stopped'} |"
        )
        previous = s
    return "\n".join(lines)


def _param_value(params: list[str], name: str, default: float) -> float:
    for p in params:
        key, _, value = p.partition(":=")
        if key.strip() == name:
            return float(value)
    return default


# -------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0,
                        help="seconds of publishing (default 60)")
    parser.add_argument("--rate", type=float, default=1000.0,
                        help="odometry messages per second (default 1000)")
    parser.add_argument("--closure-rate", type=float, default=2.0,
                        help="loop closures per second once a lap is done (default 2)")
    parser.add_argument("--speed", type=float, default=1.0, help="m/s while driving (1)")
    parser.add_argument("--lap", type=float, default=8.0, help="lap length in m (8)")
    parser.add_argument("--move", type=float, default=10.0, help="s driving per cycle (10)")
    parser.add_argument("--stop", type=float, default=4.0, help="s standing per cycle (4)")
    parser.add_argument("--keyframe-distance", type=float, default=0.025,
                        help="node keyframe_distance in m (default 0.025)")
    parser.add_argument("--table-interval", type=float, default=5.0,
                        help="seconds between table rows (default 5; samples every 1 s)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="extra node parameter, as for `--ros-args -p` (repeatable)")
    parser.add_argument("--json", type=Path, help="also write samples and results here")
    args = parser.parse_args(argv)

    from graph_slam_backend.params.config import BackendConfig

    env = isolate_ros("bench_load_log_")
    traj = Trajectory(rate=args.rate, speed=args.speed, lap=args.lap, move_s=args.move,
                      stop_s=args.stop)
    params = [f"keyframe_distance:={args.keyframe_distance}", *args.param]
    defaults = BackendConfig()
    history_size = _param_value(params, "odometry_history_size", defaults.odometry_history_size)
    history_s = _param_value(params, "odometry_history_seconds",
                             defaults.odometry_history_seconds)
    history_config = defaults.replace(odometry_history_size=int(history_size),
                                      odometry_history_seconds=history_s)
    settled = history_settled_after(history_config, args.rate, round(args.duration * args.rate))
    warmup_s = max(settled / args.rate, min(history_size / args.rate, history_s)) + 2.0
    log_dir = Path(tempfile.mkdtemp(prefix="bench_load_"))
    log_path = log_dir / "node.log"
    _log(f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}; node log: {log_path}")
    process = start_node(params, log_path)
    bench: Bench | None = None
    sampler: Sampler | None = None
    counts = Counts()
    result: dict[str, Any] = {}
    try:
        bench = Bench(process)
        bench.wait_subscribed(bench.odometry, bench.loop)
        before = bench.stats()
        rss_start = read_rss_kib(process.pid)
        _log(f"publishing {args.rate:.0f} Hz odometry for {args.duration:.0f} s ...")
        sampler = Sampler(bench, counts, traj)
        sampler.start()
        start_perf, start_monotonic = bench.run(traj, args.duration, args.closure_rate, counts)
        sent_s = time.perf_counter() - start_perf
        _log("waiting for the node to take the rest ...")
        acked = bench.odometry.wait_for_all_acked(bench.rclpy.duration.Duration(seconds=60))
        bench.loop.wait_for_all_acked(bench.rclpy.duration.Duration(seconds=30))
        # until every message is counted, or the count stops moving for 2 s
        after, received = bench.settle(before, counts.sent, timeout=60.0, still_s=2.0,
                                       poll_s=0.1)
        sampler.stop.set()
        sampler.join(10.0)
        if not sampler.samples or time.monotonic() - sampler.start_monotonic \
                - sampler.samples[-1].t > 0.5:
            sampler.take()  # a last sample after the drain
        last_cb = after.get("last_odometry_callback_monotonic") or math.nan
        busy = (after.get("odometry_callback_seconds", 0.0)
                - before.get("odometry_callback_seconds", 0.0))
        closures_received = (after.get("loop_closure_messages", 0)
                             - before.get("loop_closure_messages", 0))
        result = {
            "sent": counts.sent, "sent_hz": counts.sent / sent_s, "acked": bool(acked),
            "received": received, "dropped": counts.sent - received,
            "accepted": after["odometry_accepted"] - before["odometry_accepted"],
            "intake_hz": received / (last_cb - start_monotonic)
            if last_cb > start_monotonic else math.nan,
            "callback_us": 1e6 * busy / received if received else math.nan,
            "closures_sent": counts.closures_sent, "closures_received": closures_received,
            "closures_accepted": after["closures_accepted"] - before["closures_accepted"],
            "closures_queued_now": after.get("pending_closures", 0),
            "closures_rejected": {k: v for k, v in after.items()
                                  if k.startswith(("closures_rejected", "loop_closure_invalid",
                                                   "closure_rejected")) and v},
            "keyframes": after["keyframes"], "edges": after["edges"],
            "rss_start_kib": rss_start,
        }
    finally:
        if sampler is not None:
            sampler.stop.set()
        if bench is not None:
            bench.close()
        stop_node(process, 30.0)
    samples = sampler.samples if sampler is not None else []
    optimizations = parse_optimizations(log_path.read_text(errors="replace"))
    times = [o["time_ms"] for o in optimizations]
    memory = fit_memory(samples, warmup_s)
    load = os.getloadavg()
    print(f"# Node under load: {args.rate:.0f} Hz odometry + {args.closure_rate:g} Hz loop "
          f"closures for {args.duration:.0f} s\n")
    print(f"cpu cores: {os.cpu_count()}; load average (1/5/15 min) at the end: "
          f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}; node parameters: "
          f"{' '.join(params)}; trajectory: {args.lap:g} m laps at {args.speed:g} m/s, "
          f"{args.move:g} s driving / {args.stop:g} s stopped; node exit code "
          f"{process.returncode}; node log {log_path}\n")
    print(table(samples, args.table_interval))
    if not result:
        print("\nthe run did not complete (see the errors above)")
        return 1
    lat = percentile(times, 50), percentile(times, 95), max(times) if times else math.nan
    print(f"""
| quantity | value |
|---|---:|
| odometry sent (rate) | {result['sent']} ({result['sent_hz']:.0f} Hz) |
| odometry received by the node | {result['received']} |
| **dropped** (sent - received) | **{result['dropped']}** |
| odometry accepted by the back-end | {result['accepted']} |
| intake rate (received / first publish to last callback) | {result['intake_hz']:.0f} Hz |
| odometry callback time | {result['callback_us']:.1f} us/msg |
| loop closures sent / received / accepted | {result['closures_sent']} / \
{result['closures_received']} / {result['closures_accepted']} |
| closures still queued, rejected | {result['closures_queued_now']}, \
{result['closures_rejected'] or 'none'} |
| keyframes, edges at the end | {result['keyframes']}, {result['edges']} |
| optimizations (from the log) | {len(times)} |
| optimization time median / **p95** / max | {lat[0]:.1f} / **{lat[1]:.1f}** / \
{lat[2]:.1f} ms |
| RSS at start / end | {result['rss_start_kib'] / 1024:.1f} / \
{(samples[-1].rss_kib if samples else 0) / 1024:.1f} MiB |""")
    if optimizations:
        last = optimizations[-1]
        print(f"| last optimization | {last['keyframes']} keyframes, {last['edges']} edges, "
              f"{last['iterations']} iterations, {last['time_ms']:.1f} ms ({last['status']}) |")
    verdict = []
    verdict.append(
        f"intake: {'OK, nothing dropped' if result['dropped'] == 0 else 'DROPPED messages'}"
        f" ({result['dropped']} of {result['sent']} lost at reliable keep-last 1000)"
    )
    if sampler is not None and sampler.errors:
        verdict.append(f"sampler: {len(sampler.errors)} ~/stats calls failed "
                       f"({sampler.errors[0]})")
    verdict.append(f"optimization p95 {lat[1]:.1f} ms at up to "
                   f"{max((o['keyframes'] for o in optimizations), default=0)} keyframes")
    if memory is None:
        verdict.append(f"memory: too few samples after the {warmup_s:.0f} s warm-up "
                       "(run longer) to separate keyframes from messages")
    else:
        c = memory.bytes_per_message_when_stopped
        projected_mib = c * memory.messages_added / 2**20 if math.isfinite(c) else math.nan
        rows = "\n".join(
            f"| {w.from_s:.0f}-{w.to_s:.0f} | {'driving' if w.moving else 'stopped'} "
            f"| {w.messages} | {w.keyframes} | {w.rss_mib:+.2f} |"
            for w in memory.windows
        )
        print(
            f"\nMemory after the warm-up (t >= {memory.from_s:.0f} s, {memory.samples} "
            f"samples; by then the odometry history, {history_size:.0f} messages / "
            f"{history_s:g} s, is full and its buffer has stopped growing):\n\n"
            f"- RSS {memory.growth_mib:+.1f} MiB for {memory.keyframes_added} keyframes and "
            f"{memory.messages_added} messages;\n"
            f"- fit RSS = a + b * keyframes: b = {memory.bytes_per_keyframe / 1024:.2f} "
            f"KiB/keyframe (R^2 {memory.r2:.2f});\n"
            f"- standing still (messages, no keyframes): {c:+.1f} B/message, i.e. "
            f"{projected_mib:+.2f} MiB if it applied to every message of the window.\n\n"
            "| window [s] | robot | messages | keyframes | RSS change [MiB] |\n"
            "|---|:---|---:|---:|---:|\n" + rows
        )
        if not memory.stops:
            verdict.append("memory: no stop after the warm-up (run longer)")
        else:
            bounded = (abs(projected_mib) < max(1.0, 0.25 * abs(memory.growth_mib))
                       and all(abs(w.rss_mib) < 1.0 for w in memory.stops))
            verdict.append(
                f"memory: {memory.bytes_per_keyframe / 1024:.1f} KiB per keyframe; "
                + ("flat while only messages arrive, so the odometry history is bounded and "
                   "memory follows the keyframes" if bounded
                   else "it also grows while only messages arrive (see the stops)")
            )
    print("\nVerdict: " + "; ".join(verdict) + ".")
    if args.json:
        args.json.write_text(json.dumps({
            "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "result": result, "optimizations": optimizations,
            "samples": [asdict(s) for s in samples],
            "memory": asdict(memory) if memory else None, "warmup_s": warmup_s,
        }, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
