"""The open/close lifetime shared by the bag reader and the bag writer.

Used by :class:`~.bag_reader.BagReader` and :class:`~.bag_writer.BagWriter`.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any, Self

__all__ = ["BagFile"]


class BagFile:
    """A ``rosbags`` reader or writer handle, opened once, usable as a context manager.

    ``with`` opens the bag and closes it at the end; when the block raises, the bag is
    closed by :meth:`_close_after_error` instead (a writer aborts there).

    Parameters
    ----------
    handle
        The not yet opened ``rosbags.rosbag2.Reader`` or ``Writer`` (or ``None`` when
        :meth:`_open_handle` makes it).
    """

    def __init__(self, handle: Any) -> None:
        self._handle = handle
        self._open = False

    def open(self) -> Self:
        """Open the bag (also done by ``with``); nothing happens if it is open already."""
        if not self._open:
            self._open_handle()
            self._open = True
            self._opened()
        return self

    def close(self) -> None:
        """Close the bag (a writer finishes its files); nothing happens if it is closed."""
        if self._open:
            self._handle.close()
            self._open = False

    def _open_handle(self) -> None:
        """Open the handle (subclass hook: a reader picks its handle here)."""
        self._handle.open()

    def _opened(self) -> None:
        """Run once the handle is open (subclass hook)."""

    def _close_after_error(self) -> None:
        """End the bag after an exception in the ``with`` block (default: close)."""
        self.close()

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self._close_after_error()
