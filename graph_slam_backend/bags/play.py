"""Play a bag on live ROS 2 topics with rclpy, as ``ros2 bag play`` would.

``play BAG [--rate R] [--clock [HZ]] [--topics T ...] [--wait-for-subscribers S]``, also
``python -m graph_slam_backend.play`` and ``ros2 run graph_slam_backend play``.

* Messages are published in recorded order at their recorded (log) timing divided by
  ``--rate``, as the serialized CDR bytes from the bag (rclpy's ``Publisher.publish(bytes)``,
  i.e. ``rcl_publish_serialized_message``: nothing is deserialized).
* QoS per topic from the bag's recorded ``offered_qos_profiles`` (reliability, durability,
  keep-last depth); topics without one are reliable / volatile.  Volatile topics get a
  history depth of at least ``--qos-depth`` (default 100) so that a burst at a high rate is
  not overwritten before a reliable reader acknowledged it.
* ``--clock [HZ]`` publishes ``/clock`` (``rosgraph_msgs/Clock``, reliable, depth 1): the bag
  time at ``HZ`` (default 40) while waiting, and each message's log time right before the
  message itself, so a ``use_sim_time`` node never receives a message from its future.
* Before playing, waits (at most ``--wait-for-subscribers`` seconds) until every publisher
  has matched a subscriber; after the last message, calls ``wait_for_all_acked`` on every
  publisher (at most ``--ack-timeout`` seconds) before shutting down.

rclpy is imported only here (the rest of the package is ROS-free).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["PlayOptions", "main", "play"]

NS = 1_000_000_000
CLOCK_TOPIC = "/clock"


@dataclass
class PlayOptions:
    """Settings of :func:`play` (see the module docstring).

    Attributes
    ----------
    rate
        Playback speed factor.
    clock_hz
        Publish ``/clock`` at this rate (``None``: no clock).
    topics
        Topics to play (``None``: all).
    wait_for_subscribers_s
        Bound on the wait for subscribers before playing.
    ack_timeout_s
        Bound on ``wait_for_all_acked`` per publisher at the end.
    qos_depth
        Minimum keep-last depth of volatile publishers.
    start_delay_s
        Sleep after matching, before the first message.
    quiet
        Print nothing on success.
    """

    rate: float = 1.0
    clock_hz: float | None = None
    topics: list[str] | None = None
    wait_for_subscribers_s: float = 10.0
    ack_timeout_s: float = 10.0
    qos_depth: int = 100
    start_delay_s: float = 0.0
    quiet: bool = False


def _message_class(msgtype: str) -> Any:
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _qos_profile(recorded: tuple[Any, ...], min_depth: int) -> Any:
    """Build an rclpy QoS from the first recorded offered profile (a rosbags ``Qos``)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliability = ReliabilityPolicy.RELIABLE
    durability = DurabilityPolicy.VOLATILE
    depth = 0
    if recorded:
        q = recorded[0]
        if q.reliability.name == "BEST_EFFORT":
            reliability = ReliabilityPolicy.BEST_EFFORT
        if q.durability.name == "TRANSIENT_LOCAL":
            durability = DurabilityPolicy.TRANSIENT_LOCAL
        depth = int(q.depth) if q.history.name in ("KEEP_LAST", "SYSTEM_DEFAULT") else 0
    if durability == DurabilityPolicy.TRANSIENT_LOCAL:
        depth = max(depth, 1)
    else:
        depth = max(depth, min_depth)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=durability)


def _select_topics(available: dict, wanted: list[str] | None) -> tuple[list[str], list[str]]:
    """Bag topics to play and requested topics that the bag does not have."""
    if wanted is None:
        return list(available), []
    norm = {t.lstrip("/") for t in wanted}
    names = [t for t in available if t.lstrip("/") in norm]
    have = {t.lstrip("/") for t in available}
    return names, [t for t in wanted if t.lstrip("/") not in have]


def play(bag: str | Path, options: PlayOptions | None = None) -> dict[str, int]:
    """Publish a bag's messages on live topics (see the module docstring).

    Parameters
    ----------
    bag
        rosbag2 folder or ``.mcap`` file.
    options
        Rate, clock, topic selection, waits.

    Returns
    -------
    dict
        Number of messages published per topic.
    """
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from graph_slam_backend.bags.bag_io import BagReader

    opts = options or PlayOptions()
    if not opts.rate > 0:
        raise ValueError(f"--rate must be > 0, got {opts.rate}")
    if opts.clock_hz is not None and not opts.clock_hz > 0:
        raise ValueError(f"--clock rate must be > 0 Hz, got {opts.clock_hz}")
    published: dict[str, int] = {}
    started_rclpy = not rclpy.ok()
    if started_rclpy:
        rclpy.init()
    node = rclpy.create_node("graph_slam_play", start_parameter_services=False)
    try:
        with BagReader(bag) as reader:
            infos = reader.topics
            names, missing = _select_topics(infos, opts.topics)
            if missing and not opts.quiet:
                print(f"play: topics not in the bag: {', '.join(missing)}", file=sys.stderr)
            publishers = {
                name: node.create_publisher(
                    _message_class(infos[name].msgtype), name,
                    _qos_profile(infos[name].qos, opts.qos_depth))
                for name in names
            }
            clock = None
            if opts.clock_hz is not None:
                from rosgraph_msgs.msg import Clock

                clock = _ClockPublisher(node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(
                    history=HistoryPolicy.KEEP_LAST, depth=1,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)), Clock)
            _wait_for_subscribers(publishers, opts)
            if opts.start_delay_s > 0:
                time.sleep(opts.start_delay_s)
            period = None if clock is None else 1.0 / opts.clock_hz
            wall0: float | None = None
            bag0 = 0
            next_clock = 0.0
            for topic, _, log_time, data in reader.messages(names):
                if wall0 is None:
                    wall0, bag0 = time.monotonic(), log_time
                    next_clock = wall0 + (period or 0.0)
                target = wall0 + (log_time - bag0) / NS / opts.rate
                while (now := time.monotonic()) < target:
                    if clock is not None and now >= next_clock:
                        clock.publish(bag0 + int((now - wall0) * opts.rate * NS))
                        next_clock = now + period
                    wake = target if clock is None else min(target, next_clock)
                    time.sleep(min(max(wake - now, 0.0), 0.05))
                if clock is not None:
                    clock.publish(log_time)
                publishers[topic].publish(bytes(data))
                published[topic] = published.get(topic, 0) + 1
            timeout = Duration(nanoseconds=int(opts.ack_timeout_s * NS))
            all_pubs = dict(publishers)
            if clock is not None:
                all_pubs[CLOCK_TOPIC] = clock.publisher
            unacked = [name for name, pub in all_pubs.items()
                       if not pub.wait_for_all_acked(timeout)]
            if unacked and not opts.quiet:
                print(f"play: not all messages acknowledged on {', '.join(unacked)}",
                      file=sys.stderr)
    finally:
        node.destroy_node()
        if started_rclpy and rclpy.ok():
            rclpy.shutdown()
    return published


class _ClockPublisher:
    """Publishes ``/clock`` with never-decreasing times."""

    def __init__(self, publisher: Any, clock_cls: Any) -> None:
        self.publisher = publisher
        self._cls = clock_cls
        self._last = -1

    def publish(self, bag_ns: int) -> None:
        if bag_ns <= self._last:
            return
        msg = self._cls()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), NS)
        self.publisher.publish(msg)
        self._last = bag_ns


def _wait_for_subscribers(publishers: dict[str, Any], opts: PlayOptions) -> None:
    """Wait (bounded) until every publisher has matched at least one subscriber."""
    deadline = time.monotonic() + max(0.0, opts.wait_for_subscribers_s)
    while True:
        waiting = [n for n, p in publishers.items() if p.get_subscription_count() == 0]
        if not waiting or time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    if waiting and not opts.quiet and opts.wait_for_subscribers_s > 0:
        print(f"play: no subscriber after {opts.wait_for_subscribers_s:g} s on "
              f"{', '.join(waiting)}; playing anyway", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of the command."""
    parser = argparse.ArgumentParser(
        prog="play", description="Publish a bag's messages on ROS 2 topics at recorded timing.")
    parser.add_argument("bag", help="rosbag2 folder or .mcap file")
    parser.add_argument("--rate", "-r", type=float, default=1.0, metavar="R",
                        help="playback rate factor (default 1)")
    parser.add_argument("--clock", type=float, nargs="?", const=40.0, default=None,
                        metavar="HZ", help="publish /clock (at 40 Hz unless HZ is given)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC",
                        help="play only these topics (default: all)")
    parser.add_argument("--wait-for-subscribers", type=float, default=10.0, metavar="S",
                        help="wait at most S seconds for every topic to have a subscriber "
                             "(default 10; 0: do not wait)")
    parser.add_argument("--ack-timeout", type=float, default=10.0, metavar="S",
                        help="wait at most S seconds for reliable readers to acknowledge")
    parser.add_argument("--qos-depth", type=int, default=100, metavar="N",
                        help="minimum keep-last depth of volatile publishers (default 100)")
    parser.add_argument("--delay", type=float, default=0.0, metavar="S",
                        help="sleep S seconds after matching, before the first message")
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command; return the exit status (0 ok, 2 bad input, 130 interrupted)."""
    from rosbags.rosbag2 import ReaderError

    args = build_parser().parse_args(argv)
    opts = PlayOptions(rate=args.rate, clock_hz=args.clock, topics=args.topics,
                       wait_for_subscribers_s=args.wait_for_subscribers,
                       ack_timeout_s=args.ack_timeout, qos_depth=args.qos_depth,
                       start_delay_s=args.delay, quiet=args.quiet)
    start = time.monotonic()
    try:
        published = play(args.bag, opts)
    except KeyboardInterrupt:
        return 130
    except (OSError, ValueError, ReaderError) as exc:
        print(f"play: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        total = sum(published.values())
        print(f"played {total} messages in {time.monotonic() - start:.1f} s: "
              + ", ".join(f"{k} {v}" for k, v in sorted(published.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
