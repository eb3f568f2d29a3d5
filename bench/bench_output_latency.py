"""How long the node's outputs wait while optimizations run, on a map of 10k-30k keyframes.

The node's worker (``graph_slam_backend.ros.worker``: an optimizer thread and a publisher
thread, rclpy-free) runs on a session that already holds the first ``--size`` keyframes of
a scale drive (``eval/scale_drives``; fed at bag time, optimized every 100 keyframes and at
the end, untimed). Then the
rest of the drive arrives in real time, as the node takes it: odometry at 10 Hz and the
loop closures 0.5 s after their newer stamp (``bags.bag_messages``, as ``make_bag``
writes them), the optimization timer every ``optimization_period`` (1 s), everything
under the back-end lock as the executor thread does. For every odometry message the bench
records when its ``corrected_pose`` reached the publication callable (what
``OutputPublisher.publish`` would send), and prints that latency beside the wall times of
the optimizations that ran meanwhile (``optimization_run_ms``) and the runs during which
outputs went out ahead of their result (``optimization_lag_ms``). With the single worker
thread before, a message that arrived during a run waited for its end.

Usage: ``.venv/bin/python bench/bench_output_latency.py [--kind multilevel_drive]
[--size 10000] [--live 60]``
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from streaming import bag_session, take  # noqa: E402
from streaming import events as stream_events  # noqa: E402

from graph_slam_backend.eval.scale_drives import (  # noqa: E402
    ScaleDriveConfig,
    simulate_scale_drive,
)
from graph_slam_backend.ros.worker import Worker  # noqa: E402
from graph_slam_backend.session.driver import Outputs, SessionConfig  # noqa: E402
from graph_slam_backend.session.run_times import RunTimes  # noqa: E402


class _Publications:
    """The publication callable: when each odometry stamp's corrected pose went out."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pose_at: dict[int, float] = {}
        self.graphs = 0

    def __call__(self, outputs: Outputs) -> int:
        now = time.monotonic()
        with self.lock:
            for pose in outputs.poses:
                self.pose_at.setdefault(int(pose.stamp_ns), now)
            self.graphs += bool(outputs.graph)
        return 0


def main() -> None:
    """Build the map, stream the rest live through the worker, print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kind", default="multilevel_drive",
                   choices=["city_walk", "multilevel_drive"])
    p.add_argument("--size", type=int, default=10000, help="keyframes in the map at the start")
    p.add_argument("--live", type=float, default=60.0, help="seconds streamed in real time")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    logging.disable(logging.WARNING)
    drive = simulate_scale_drive(ScaleDriveConfig(kind=args.kind, num_poses=args.size, seed=0))
    extra = int(args.live / drive.node_period_s) + 2
    drive = simulate_scale_drive(ScaleDriveConfig(kind=args.kind, num_poses=args.size + extra,
                                                  seed=args.seed))
    session, messages = bag_session(drive.graph, drive.ground_truth, drive.node_period_s, 1.0,
                                    SessionConfig(pose_per_message=True), seed=args.seed)
    config = session.backend.config
    events = stream_events(messages)
    split = int(messages.node_stamps_ns[args.size])
    built = time.perf_counter()
    live = [e for e in events if e[0] >= split]
    for log_time, kind, k in events:  # a tick every 100 keyframes, as bench_scale.py
        if log_time >= split:
            break
        before = session.backend.num_keyframes
        take(session, messages, kind, k)
        if session.backend.num_keyframes // 100 > before // 100:
            session.tick(log_time)  # the timer's run (per-tick limits), not a refinement
            session.optimize_now()
    session.optimize_now(force=True)
    session.take_outputs()
    session.run_times = RunTimes()  # the live runs only
    print(f"{args.kind}: {session.backend.num_keyframes} keyframes in the map "
          f"(built in {time.perf_counter() - built:.1f} s), then {len(live)} messages in "
          f"{args.live:.0f} s live", file=sys.stderr)

    lock, sent, errors = threading.Lock(), _Publications(), []
    log = type("Log", (), {"error": lambda self, m: errors.append(m)})()
    worker = Worker(session, lock, sent, lambda: None, lambda: None, log, lambda: True)
    arrived: dict[int, float] = {}
    worker.start()
    start, base = time.monotonic(), live[0][0]
    next_tick = start + config.optimization_period
    try:
        for log_time, kind, k in live:
            due = start + (log_time - base) / 1e9
            while True:  # the timer, between messages
                now = time.monotonic()
                if next_tick <= min(due, now):
                    with lock:
                        session.tick(time.monotonic_ns())
                    worker.notify()
                    next_tick += config.optimization_period
                    continue
                if now >= due:
                    break
                time.sleep(min(due, next_tick) - now)
            with lock:
                take(session, messages, kind, k)
            if kind == 0:
                arrived[int(messages.odometry_stamps_ns[k])] = time.monotonic()
            worker.notify()
        time.sleep(0.5)
    finally:
        worker.stop()
    with sent.lock:
        waits = np.array([1e3 * (sent.pose_at[s] - t) for s, t in arrived.items()
                          if s in sent.pose_at])
    runs, lag = session.run_times.as_dict(), worker.lag.as_dict()
    print("| map | odometry messages | published | corrected_pose latency p50 / p95 / max "
          "[ms] | optimizations | run p50 / p95 / max [ms] | runs with outputs ahead | "
          "their p95 / max [ms] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    lag_cells = (f"{lag['p95_ms']:.0f} / {lag['max_ms']:.0f}" if lag["count"] else "-")
    print(f"| {args.kind} {args.size} | {len(arrived)} | {waits.size} | "
          f"{np.percentile(waits, 50):.1f} / {np.percentile(waits, 95):.1f} / "
          f"{waits.max():.1f} | {runs['count']} | {runs['p50_ms']:.0f} / {runs['p95_ms']:.0f} / "
          f"{runs['max_ms']:.0f} | {lag['count']} | {lag_cells} |")
    if errors:
        print("worker errors:", errors, file=sys.stderr)


if __name__ == "__main__":
    main()
