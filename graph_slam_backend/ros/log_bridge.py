"""Forward the back-end's :mod:`logging` records to an rcl logger, throttled (rclpy-free).

The back-end logs through the ``graph_slam_backend`` logger; the node installs a
:class:`_RosLogHandler` on it with the node's logger (anything with ``debug`` / ``info`` /
``warning`` / ``error`` methods), so the records appear in the ROS log.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

__all__ = ["WARNING_THROTTLE_S", "_RosLogHandler", "install", "uninstall"]

#: Identical warnings (same logger and format) are logged at most once per this interval.
WARNING_THROTTLE_S = 1.0


class _RosLogHandler(logging.Handler):
    """Forward the back-end's :mod:`logging` records to the node's rcl logger.

    Warnings are throttled per format string and leading arguments (all but the last one,
    the detail), i.e. per kind of rejection: a stream of bad messages would otherwise flood
    the log.  The count of suppressed ones is added to the next one let through.

    Parameters
    ----------
    logger
        The rcl logger (``node.get_logger()``).
    throttle_s
        Throttling interval of identical warnings, seconds.
    """

    def __init__(self, logger: Any, throttle_s: float = WARNING_THROTTLE_S) -> None:
        super().__init__(level=logging.INFO)
        self._logger = logger
        self._throttle_s = throttle_s
        self._last: dict[tuple[str, str, str], float] = {}
        self._suppressed: dict[tuple[str, str, str], int] = {}
        self._guard = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        """Log ``record`` on the rcl logger (warnings throttled); never raises."""
        try:
            text = record.getMessage()
            if record.levelno >= logging.WARNING:
                args = record.args if isinstance(record.args, tuple) else ()
                key = (record.name, str(record.msg), repr(args[:-1]))  # all but the detail
                now = time.monotonic()
                with self._guard:
                    if now - self._last.get(key, -math.inf) < self._throttle_s:
                        self._suppressed[key] = self._suppressed.get(key, 0) + 1
                        return
                    self._last[key] = now
                    skipped = self._suppressed.pop(key, 0)
                if skipped:
                    text += f" ({skipped} similar messages suppressed)"
            if record.levelno >= logging.ERROR:
                self._logger.error(text)
            elif record.levelno >= logging.WARNING:
                self._logger.warning(text)
            elif record.levelno >= logging.INFO:
                self._logger.info(text)
            else:
                self._logger.debug(text)
        except Exception:  # logging must never raise into the caller
            self.handleError(record)


def install(handler: _RosLogHandler, name: str = "graph_slam_backend") -> logging.Logger:
    """Send the records of logger ``name`` (the back-end's) to ``handler`` only."""
    logger = logging.getLogger(name)
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    return logger


def uninstall(handler: _RosLogHandler, name: str = "graph_slam_backend") -> None:
    """Undo :func:`install`."""
    logger = logging.getLogger(name)
    if handler in logger.handlers:
        logger.removeHandler(handler)
        logger.propagate = True
