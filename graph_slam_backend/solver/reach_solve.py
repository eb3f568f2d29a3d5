"""Forward solves restricted to the elimination-tree reach: ``W^T H^-1 W`` per pose pair.

With ``P H P^T = L L^T`` (CHOLMOD's supernodal factor), ``W^T H^-1 W = Y^T Y``, ``Y = L^-1 P
W``.  A column of ``P W`` that is non-zero only on the rows of a few poses has a solution
non-zero only on the *reach* of those rows: the rows and all their ancestors in the
elimination tree (``parent[c]``, the first row below the diagonal of column ``c`` of ``L``).
The reach is closed upwards, and column ``c`` of ``L`` is non-zero only on ``c``'s
ancestors, so ``L y = b`` restricted to the reach's rows and columns is the whole system:
each pair costs one dense triangular solve of its reach (a few hundred to a thousand rows
on the 10k-keyframe 3D scale drive, of 60,000), never a pass over the whole factor.

The reach is walked a chain at a time: the factor's columns fall into runs ``c, c+1, ...,
e`` where each column's parent is the next (a supernode's columns), so a pair's walk is as
many steps as it has runs on its path to the root, all pairs at once.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LowerFactor", "reach_grams"]


class LowerFactor:
    """``L`` of ``P H P^T = L L^T`` as CSC arrays, ``position[v]`` the row of variable ``v``."""

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, data: np.ndarray,
                 position: np.ndarray) -> None:
        self.indptr, self.indices, self.data, self.position = indptr, indices, data, position
        n = indptr.size - 1
        count = np.diff(indptr)
        parent = np.full(n, -1, np.int64)
        below = count > 1  # the diagonal comes first in each column
        parent[below] = indices[indptr[:-1][below] + 1]
        self.parent = parent
        chained = np.zeros(n, bool)
        chained[:-1] = parent[:-1] == np.arange(1, n)
        start = np.ones(n, bool)
        start[1:] = ~chained[:-1]
        run = np.cumsum(start) - 1
        ends = np.flatnonzero(~chained)  # the last column of each run
        self.run_end = ends[run]  # the last column of each column's run

    def reach(self, rows: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the reach of each owner's ``rows``: sorted ``(owner, row)`` pairs."""
        got_owner, got_first, got_last = [], [], []
        front, who = rows, owner
        while front.size:
            key = np.unique(who * (self.parent.size + 1) + front)  # one walk per owner and row
            who, front = np.divmod(key, self.parent.size + 1)
            last = self.run_end[front]
            got_owner.append(who)
            got_first.append(front)
            got_last.append(last)
            front = self.parent[last]
            keep = front >= 0
            front, who = front[keep], who[keep]
        who, first, last = (np.concatenate(x) for x in (got_owner, got_first, got_last))
        length = last - first + 1
        offsets = np.repeat(first - np.cumsum(length) + length, length)
        span = np.arange(int(length.sum())) + offsets
        key = np.unique(np.repeat(who, length) * (self.parent.size + 1) + span)
        return np.divmod(key, self.parent.size + 1)


def reach_grams(factor: LowerFactor, variables: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Return ``Y_k^T Y_k`` ``(K, d, d)``, ``Y_k = L^-1 P W_k`` over each reach.

    ``variables`` ``(K, r)``: the variables (before the permutation) where ``W_k`` is
    non-zero, ``-1`` for none; ``values`` ``(K, r, d)``: ``W_k``'s rows there.
    """
    from scipy.linalg import solve_triangular  # here: a batch optimize never imports it

    k_all, _, d = values.shape
    out = np.zeros((k_all, d, d))
    live = variables >= 0
    owner = np.nonzero(live)[0]
    rows = factor.position[variables[live]]
    if not rows.size:
        return out
    who, reach = factor.reach(rows, owner)
    bounds = np.searchsorted(who, np.arange(k_all + 1))
    ip, ix, dv = factor.indptr, factor.indices, factor.data
    local = np.full(factor.parent.size, -1, np.int64)
    for k in np.unique(owner).tolist():
        r = reach[bounds[k]:bounds[k + 1]]
        m = r.size
        local[r] = np.arange(m)
        count = ip[r + 1] - ip[r]
        at = np.repeat(ip[r] - np.cumsum(count) + count, count) + np.arange(int(count.sum()))
        row = local[ix[at]]
        if (row < 0).any():  # not closed upwards: not a factor's pattern
            raise ValueError("a column of L reaches outside its elimination-tree reach")
        dense = np.zeros((m, m))
        dense[row, np.repeat(np.arange(m), count)] = dv[at]
        b = np.zeros((m, d))
        mine = live[k]
        np.add.at(b, local[factor.position[variables[k][mine]]], values[k][mine])
        y = solve_triangular(dense, b, lower=True, check_finite=False)
        out[k] = y.T @ y
        local[r] = -1
    return out
