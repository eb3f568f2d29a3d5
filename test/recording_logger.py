"""A logger stand-in that records ``(level, text)`` lines, for the ROS-free tests of ROS-tier
helpers that take a ``get_logger()``-like object (``info``, ``warning``, ``error``, ...)."""

from __future__ import annotations


class Logger:
    """Record every call ``logger.<level>(text)`` as ``(level, text)`` in :attr:`lines`."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def __getattr__(self, level):
        return lambda text: self.lines.append((level, text))

    def count(self, level: str, words: str = "") -> int:
        """Return how many lines at ``level`` contain ``words``."""
        return sum(1 for lv, text in self.lines if lv == level and words in text)
