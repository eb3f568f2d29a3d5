"""Where a Bayes tree's cliques keep their numbers: one chunk per elimination, released.

Each elimination writes its cliques' ``[L11; L21]``, ``y`` (``l_chunks``) and ``U``, ``u``
(``u_chunks``) into one new chunk; nothing is copied when cliques die.  A chunk without
live cliques is freed, and the few live cliques of a mostly dead chunk are copied into a
new one, so memory follows the live tree over hours of updates.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.solver.tree_arrays import EMPTY, offsets

__all__ = ["CliqueChunks"]


class CliqueChunks:
    """The chunk bookkeeping of :class:`~graph_slam_backend.solver.bayes_tree.BayesTree`."""

    def chunk_live_array(self) -> np.ndarray:
        """Return the live values per chunk as an array (written back by the caller)."""
        self._chunk_live = np.asarray(self.chunk_live, np.int64)
        return self._chunk_live

    def _values(self, slots: np.ndarray) -> np.ndarray:
        """Return the floats each clique holds in its chunk (``L``, ``y``, ``U``, ``u``)."""
        f, s = self.nf[slots] * self.d, self.ns[slots] * self.d
        return (f + s) * f + f + s * s + s

    def _release_chunks(self) -> None:
        """Free chunks without live cliques; move the few live ones out of sparse chunks.

        A chunk whose live cliques hold under a quarter of it (the top it was made for has
        been re-eliminated since) has them copied into one new chunk, so memory stays in
        proportion to the live tree over hours of updates.
        """
        live = self._chunk_live
        sizes = np.array([a.size + b.size for a, b in zip(self.l_chunks, self.u_chunks,
                                                           strict=True)], np.int64)
        for c in np.flatnonzero(live == 0).tolist():
            self.l_chunks[c] = self.u_chunks[c] = EMPTY
        sparse = np.flatnonzero((live > 0) & (4 * live < sizes))
        sparse = sparse[sparse < len(self.l_chunks) - 1]
        self.chunk_live = live.tolist()
        if sparse.size:
            self._rehome(sparse)

    def _rehome(self, chunks: np.ndarray) -> None:
        """Copy the live cliques of ``chunks`` into one new chunk; free those chunks."""
        alive = np.flatnonzero(self.alive[:self.num_slots])
        movers = alive[np.isin(self.chunk[alive], chunks)]
        d = self.d
        f, s = self.nf[movers] * d, self.ns[movers] * d
        l_sizes, u_sizes = (f + s) * f + f, s * s + s
        l_off, l_total = offsets(l_sizes)
        u_off, u_total = offsets(u_sizes)
        out_l, out_u = np.empty(l_total), np.empty(u_total)
        for k, slot in enumerate(movers.tolist()):  # a copy per moved clique
            c, a, b = self.chunk[slot], self.mat_off[slot], self.upd_off[slot]
            out_l[l_off[k]:l_off[k] + l_sizes[k]] = self.l_chunks[c][a:a + l_sizes[k]]
            out_u[u_off[k]:u_off[k] + u_sizes[k]] = self.u_chunks[c][b:b + u_sizes[k]]
        for c in chunks.tolist():
            self.l_chunks[c] = self.u_chunks[c] = EMPTY
            self.chunk_live[c] = 0
        self.chunk[movers] = len(self.l_chunks)
        self.mat_off[movers], self.upd_off[movers] = l_off, u_off
        self.l_chunks.append(out_l)
        self.u_chunks.append(out_u)
        self.chunk_live.append(l_total + u_total)
