"""Odometry intake of the ROS node: how fast can odometry arrive without being lost?

Run from the repository root::

    .venv/bin/python bench/bench_node_intake.py                    # 1, 2 and 5 kHz
    .venv/bin/python bench/bench_node_intake.py --rates 2000 --count 20000
    .venv/bin/python bench/bench_node_intake.py --param keyframe_distance:=0.0

The script starts the node (``python -m graph_slam_backend.node``, the same code as
``ros2 run graph_slam_backend node``) as a child process, on its own ROS domain with
localhost-only discovery, and publishes from this process.  For each target rate it calls
``~/reset``, publishes ``--count`` ``geometry_msgs/PoseWithCovarianceStamped`` odometry
messages (reliable, keep last 1000, as the node subscribes; paced in 1 ms ticks, or by
busy waiting with ``--pacing spin``), waits until every message is acknowledged, reads the
node's counters through ``~/stats`` and reports:

* **sent rate**: messages / time from the first to the last ``publish`` call;
* **received, accepted**: odometry callbacks run by the node and messages its back-end
  accepted during the run (differences of the counters before and after);
* **lost**: sent minus received.  Reliable keep-last delivery drops only when a history
  of 1000 messages (the node's queue, or this publisher's unacknowledged ones)
  overflows, i.e. when the node fell more than 1000 messages behind;
* **intake rate**: received / time from the first ``publish`` to the end of the node's last
  odometry callback (``time.monotonic()`` is system wide, so the two processes compare);
* **callback us/msg**: time spent in the node's odometry callback per message (conversion
  with msg_adapters plus the back-end); the rest of the per-message cost is rclpy's.

The robot moves 1 mm per message (1 m/s at 1 kHz), so with the default keyframe
thresholds every 500th message is a keyframe; the node keeps optimizing on its timer
meanwhile.  Numbers only, no pass/fail: the machine may be busy with other work.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from node_harness import BenchClient, isolate_ros, paced, start_node, stop_node


class Bench(BenchClient):
    """The bench's rclpy node: an odometry publisher and ``std_srvs/Trigger`` clients."""

    def __init__(self, node_process: subprocess.Popen) -> None:
        super().__init__(node_process, "bench_node_intake")
        from geometry_msgs.msg import PoseWithCovarianceStamped

        self.msg_type = PoseWithCovarianceStamped
        self.publisher = self.input_publisher("odometry")

    def run(self, rate: float, count: int, t0_ns: int, pacing: str = "tick") -> dict[str, Any]:
        """Publish ``count`` messages at ``rate`` Hz and measure what the node took.

        ``pacing``: ``'spin'`` busy-waits until each message's time (exact spacing, but
        this process then takes a whole core); ``'tick'`` sleeps in 1 ms ticks and sends
        the messages that are due at each tick (the mean rate is the same).
        """
        self.call("reset")
        before = self.stats()
        msg = self.msg_type()
        msg.header.frame_id = "odom"
        msg.pose.pose.orientation.w = 1.0
        cov = [0.0] * 36
        for k, v in zip((0, 7, 14, 21, 28, 35), (1e-6, 1e-6, 1e-6, 1e-8, 1e-8, 1e-7),
                        strict=True):
            cov[k] = v
        msg.pose.covariance = cov
        stamp = msg.header.stamp
        position = msg.pose.pose.position
        publish = self.publisher.publish
        perf = time.perf_counter
        start_monotonic = time.monotonic()
        start = perf()
        for k in paced(count, rate, start, spin=pacing == "spin"):
            ns = t0_ns + k * 1_000_000  # 1 ms apart in stamp time, whatever the rate
            stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)
            position.x = 1e-3 * k
            publish(msg)
        sent_s = perf() - start
        acked = self.publisher.wait_for_all_acked(self.rclpy.duration.Duration(seconds=60))
        # settle: wait until the node has run every callback (or stopped receiving)
        after, received = self.settle(before, count, timeout=30.0, still_s=1.0, poll_s=0.05)
        accepted = after["odometry_accepted"] - before["odometry_accepted"]
        busy = after["odometry_callback_seconds"] - before["odometry_callback_seconds"]
        last_cb = after["last_odometry_callback_monotonic"] or math.nan
        window = last_cb - start_monotonic
        return {
            "target_hz": rate,
            "sent": count,
            "sent_hz": count / sent_s if sent_s > 0 else math.inf,
            "acked": bool(acked),
            "received": received,
            "accepted": accepted,
            "lost": count - received,
            "intake_hz": received / window if window > 0 else math.nan,
            "callback_us": 1e6 * busy / received if received else math.nan,
            "keyframes": after["keyframes"],
        }


def report(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| target [Hz] | sent rate [Hz] | sent | received | accepted | lost | intake [Hz] "
        "| callback [us/msg] | keyframes |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['target_hz']:.0f} | {r['sent_hz']:.0f} | {r['sent']} | {r['received']} "
            f"| {r['accepted']} | {r['lost']} | {r['intake_hz']:.0f} "
            f"| {r['callback_us']:.1f} | {r['keyframes']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0, 5000.0],
                        help="target publish rates in Hz (default: 1000 2000 5000)")
    parser.add_argument("--count", type=int, default=10000,
                        help="messages per rate (default 10000)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="extra node parameter, as for `--ros-args -p` (repeatable)")
    parser.add_argument("--pacing", choices=("tick", "spin"), default="tick",
                        help="tick: sleep in 1 ms ticks, sending the messages due (default); "
                        "spin: busy-wait for each message (exact spacing, costs a core)")
    parser.add_argument("--json", type=Path, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)

    env = isolate_ros("bench_node_intake_log_")
    log_dir = Path(tempfile.mkdtemp(prefix="bench_node_intake_"))
    log_path = log_dir / "node.log"
    print(f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}; node log: {log_path}", file=sys.stderr)
    process = start_node(["optimization_period:=1.0", *args.param], log_path)
    bench = None
    rows = []
    try:
        bench = Bench(process)
        bench.wait_subscribed(bench.publisher)
        bench.call("stats")  # services discovered too
        t0_ns = 1_000_000_000_000
        for rate in args.rates:
            print(f"publishing {args.count} messages at {rate:.0f} Hz ...", file=sys.stderr)
            row = bench.run(rate, args.count, t0_ns, args.pacing)
            rows.append(row)
            print(f"  -> {row}", file=sys.stderr)
    finally:
        if bench is not None:
            bench.close()
        stop_node(process, 20.0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    print(f"cpu cores: {os.cpu_count()}; load average (1 min) at the end: {load:.1f}; "
          f"messages per rate: {args.count}; pacing: {args.pacing}; node exit code: "
          f"{process.returncode}")
    print(report(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
