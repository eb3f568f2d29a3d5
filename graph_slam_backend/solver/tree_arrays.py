"""Arrays of the Bayes tree: factor blocks to assemble, reports, index helpers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EMPTY", "FactorBlocks", "TreeStats", "csc", "depths", "group_pointers", "lower_blocks",
           "offsets", "pointers", "ranges", "update_size"]


def ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenate ``arange(s, s + n)`` for every ``(s, n)`` (vectorized)."""
    lengths = np.asarray(lengths, np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    ends = np.cumsum(lengths)
    offsets = np.repeat(np.asarray(starts, np.int64) - (ends - lengths), lengths)
    return offsets + np.arange(total, dtype=np.int64)


@dataclass
class FactorBlocks:
    """Linearized factors to assemble: per factor its poses and ``H``, ``b`` blocks.

    ``pose_j = -1`` for a factor on ``pose_i`` alone (an edge to a fixed pose).  ``hii``
    etc. are ``(K, d, d)``, ``gi, gj`` ``(K, d)`` (``b = J^T W e``).
    """

    pose_i: np.ndarray
    pose_j: np.ndarray
    hii: np.ndarray
    hij: np.ndarray
    hjj: np.ndarray
    gi: np.ndarray
    gj: np.ndarray


@dataclass
class TreeStats:
    """What one elimination did: poses and cliques re-eliminated, kept subtrees, fill."""

    poses: int = 0
    cliques: int = 0
    orphans: int = 0
    factor_entries: int = 0


def depths(parent: np.ndarray) -> np.ndarray:
    """Return each node's depth in a forest by pointer doubling (``log2(depth)`` rounds)."""
    depth = (parent >= 0).astype(np.int64)
    jump = parent.copy()
    while True:
        up = jump >= 0
        if not up.any():
            return depth
        target = np.where(up, jump, 0)
        depth = depth + np.where(up, depth[target], 0)
        jump = np.where(up, jump[target], -1)


EMPTY = np.zeros(0)
"""A freed chunk."""


def update_size(s: np.ndarray) -> np.ndarray:
    """Floats of a clique's update over ``s`` scalars: ``U`` packed lower, then ``u``."""
    return s * (s + 1) // 2 + s


def offsets(sizes: np.ndarray) -> tuple[np.ndarray, int]:
    """Return where each of consecutive blocks of ``sizes`` starts, and their total."""
    off = np.zeros(sizes.shape[0], np.int64)
    if sizes.shape[0] > 1:
        np.cumsum(sizes[:-1], out=off[1:])
    return off, int(sizes.sum())


def csc(n: int, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(ptr, idx)``: for each column ``lo``, its rows ``hi`` (``hi > lo``)."""
    order = np.argsort(lo, kind="stable")
    return group_pointers(lo, n), np.ascontiguousarray(hi[order], dtype=np.int64)


def pointers(sizes: np.ndarray) -> np.ndarray:
    """Return CSR-style pointers ``(len + 1,)`` of consecutive runs of ``sizes``."""
    ptr = np.zeros(sizes.shape[0] + 1, np.int64)
    np.cumsum(sizes, out=ptr[1:])
    return ptr


def group_pointers(groups: np.ndarray, count: int) -> np.ndarray:
    """Return CSR-style pointers of items sorted by ``groups`` (``0..count-1``)."""
    return pointers(np.bincount(groups, minlength=count))


def lower_blocks(blocks: FactorBlocks, pi: np.ndarray, pj: np.ndarray, clique: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return the factors' lower-triangle blocks ``(row, col, value, clique)``."""
    pair = pj >= 0
    i_later = pi > pj
    # the off-diagonal block at (later, earlier): H_ij when i is later, else H_ji = H_ij^T
    off = np.where(i_later[pair, None, None], blocks.hij[pair],
                   np.swapaxes(blocks.hij[pair], 1, 2))
    rows = np.concatenate([pi, pj[pair], np.maximum(pi[pair], pj[pair])])
    cols = np.concatenate([pi, pj[pair], np.minimum(pi[pair], pj[pair])])
    values = np.concatenate([blocks.hii, blocks.hjj[pair], off])
    cliques = np.concatenate([clique, clique[pair], clique[pair]])
    return rows, cols, values, cliques
