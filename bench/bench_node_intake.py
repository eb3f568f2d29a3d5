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
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
NODE = "/graph_slam_backend"


def _isolate_ros() -> dict[str, str]:
    """Own ROS domain (unless one is set), localhost discovery, a log dir: set in os.environ."""
    values = {
        "ROS_DOMAIN_ID": os.environ.get("GSB_BENCH_DOMAIN_ID", str(102 + os.getpid() % 100)),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"),
    }
    if "ROS_LOG_DIR" not in os.environ and "HOME" not in os.environ:
        values["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="bench_node_intake_log_")
    os.environ.update(values)
    return values


class Bench:
    """The test-side rclpy node: a publisher and ``std_srvs/Trigger`` clients."""

    def __init__(self, node_process: subprocess.Popen) -> None:
        import rclpy
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.rclpy = rclpy
        self.process = node_process
        rclpy.init()
        self.node = rclpy.create_node("bench_node_intake")
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1000,
            reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
        )
        self.msg_type = PoseWithCovarianceStamped
        self.publisher = self.node.create_publisher(PoseWithCovarianceStamped, "odometry", qos)
        self.clients: dict[str, Any] = {}

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown()

    def spin_until(self, predicate: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.process.poll() is not None:
                raise RuntimeError(f"the node exited (code {self.process.returncode})")
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out after {timeout} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def call(self, service: str, timeout: float = 30.0) -> Any:
        from std_srvs.srv import Trigger

        client = self.clients.get(service)
        if client is None:
            client = self.clients[service] = self.node.create_client(
                Trigger, f"{NODE}/{service}"
            )
        self.spin_until(client.service_is_ready, 30.0, f"service {service}")
        future = client.call_async(Trigger.Request())
        self.spin_until(future.done, timeout, f"the response of {service}")
        response = future.result()
        if not response.success:
            raise RuntimeError(f"{service} failed: {response.message}")
        return response

    def stats(self) -> dict[str, Any]:
        return json.loads(self.call("stats").message)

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
        period = 1.0 / rate
        stamp = msg.header.stamp
        position = msg.pose.pose.position
        publish = self.publisher.publish
        perf = time.perf_counter
        tick = pacing == "tick"
        start_monotonic = time.monotonic()
        start = perf()
        for k in range(count):
            ns = t0_ns + k * 1_000_000  # 1 ms apart in stamp time, whatever the rate
            stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)
            position.x = 1e-3 * k
            target = start + k * period
            if tick:
                ahead = target - perf()
                if ahead > 0.0:
                    time.sleep(max(ahead, 0.001))
            else:
                while perf() < target:
                    pass
            publish(msg)
        sent_s = perf() - start
        acked = self.publisher.wait_for_all_acked(self.rclpy.duration.Duration(seconds=60))
        # settle: wait until the node has run every callback (or stopped receiving)
        deadline = time.monotonic() + 30.0
        last_seen, still_since = -1, time.monotonic()
        while True:
            after = self.stats()
            received = after.get("odometry_messages", 0) - before.get("odometry_messages", 0)
            if received >= count:
                break
            if received != last_seen:
                last_seen, still_since = received, time.monotonic()
            elif time.monotonic() - still_since > 1.0 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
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


def start_node(params: list[str], log_path: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "graph_slam_backend.node", "--ros-args"]
    for p in params:
        cmd += ["-p", p]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p
    )
    with log_path.open("w") as log:
        return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, cwd=REPO_ROOT)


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

    env = _isolate_ros()
    log_dir = Path(tempfile.mkdtemp(prefix="bench_node_intake_"))
    log_path = log_dir / "node.log"
    print(f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}; node log: {log_path}", file=sys.stderr)
    process = start_node(["optimization_period:=1.0", *args.param], log_path)
    bench = None
    rows = []
    try:
        bench = Bench(process)
        bench.spin_until(lambda: bench.publisher.get_subscription_count() >= 1, 30.0,
                         "the node to subscribe to odometry")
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
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(20.0)
            except subprocess.TimeoutExpired:
                process.kill()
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
