"""Entry point of ``ros2 run graph_slam_backend node``: spin, signals, ordered shutdown."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from graph_slam_backend.ros.graph_file import StartupError
from graph_slam_backend.ros.node import NODE_NAME, BackendNode

__all__ = ["main"]


def _spin(executor: SingleThreadedExecutor, failures: list[BaseException]) -> None:
    """Spin until the executor is shut down; record an escaping exception."""
    try:
        executor.spin()
    except ExternalShutdownException:
        pass
    except BaseException as exc:  # reported by main()
        failures.append(exc)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run graph_slam_backend node``; returns the exit code.

    SIGINT and SIGTERM are handled here, not by rclpy, so that shutdown runs in order
    while ROS is still up: stop the executor, stop the worker, autosave (if enabled),
    destroy the node, shut rclpy down.  The executor spins in a thread; the main thread
    waits for a signal.

    Returns
    -------
    int
        0 after SIGINT / SIGTERM, 1 when ROS cannot start or the executor failed, 2 for an
        invalid parameter or ``graph_file``.
    """
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # e.g. an unreadable --params-file
        print(f"{NODE_NAME}: cannot initialize ROS: {exc}", file=sys.stderr)
        return 1
    try:
        node = BackendNode()
    except StartupError as exc:
        rclpy.logging.get_logger(NODE_NAME).error(str(exc))
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    failures: list[BaseException] = []
    spinner = threading.Thread(target=_spin, args=(executor, failures), name="executor")
    spinner.start()
    while not stop.wait(0.5) and spinner.is_alive():
        pass
    executor.shutdown(timeout_sec=5.0)
    spinner.join(timeout=5.0)
    code = 0
    if failures:
        node.get_logger().error(f"executor stopped: {failures[0]!r}")
        code = 1
    try:
        node.destroy_node()
    except Exception as exc:  # never a traceback on the way out
        print(f"{NODE_NAME}: error during shutdown: {exc}", file=sys.stderr)
        code = code or 1
    rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
