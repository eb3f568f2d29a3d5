"""An array that grows along its first axis with amortized constant cost (capacity doubling)."""

from __future__ import annotations

from typing import Any

import numpy as np


class GrowableArray:
    """Rows of a fixed shape ``tail`` appended in batches or one at a time.

    Parameters
    ----------
    tail : tuple of int
        Shape of one row.
    dtype : type
        Element type.
    capacity : int
        Initial capacity (rows).

    """

    def __init__(self, tail: tuple[int, ...], dtype: Any, capacity: int = 8) -> None:
        self._data = np.zeros((max(capacity, 1),) + tuple(tail), dtype=dtype)
        self.size = 0

    def view(self) -> np.ndarray:
        """Return the filled rows (a view)."""
        return self._data[: self.size]

    def _reserve(self, n: int) -> None:
        if n > self._data.shape[0]:
            grown = np.zeros((max(n, 2 * self._data.shape[0]),) + self._data.shape[1:],
                             self._data.dtype)
            grown[: self.size] = self._data[: self.size]
            self._data = grown

    def append(self, rows: np.ndarray) -> None:
        """Append a batch of rows, shape ``(K,) + tail``."""
        rows = np.asarray(rows)
        n = self.size + rows.shape[0]
        self._reserve(n)
        self._data[self.size:n] = rows
        self.size = n

    def append_one(self, row: Any) -> None:
        """Append one row (the cheap per-message path)."""
        self._reserve(self.size + 1)
        self._data[self.size] = row
        self.size += 1

    def clear(self) -> None:
        """Drop every row (the capacity is kept)."""
        self.size = 0

    def replace(self, rows: np.ndarray) -> None:
        """Replace every row by ``rows``."""
        self.clear()
        self.append(rows)

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the rows where ``mask`` is true, in order."""
        kept = self._data[: self.size][mask]
        self._data[: kept.shape[0]] = kept
        self.size = kept.shape[0]

    def copy(self) -> GrowableArray:
        """Return an independent copy."""
        out = GrowableArray.__new__(GrowableArray)
        out._data = self._data.copy()
        out.size = self.size
        return out
