"""Where a Bayes tree's cliques keep their numbers: one chunk per elimination, released.

Each elimination writes its cliques' ``[L11; L21]``, ``y`` (``l_chunks``) and ``U``, ``u``
(``u_chunks``) into one new chunk; nothing is copied when cliques die.  A chunk without
live cliques is freed, and the few live cliques of a mostly dead chunk are copied into a
new one, so memory follows the live tree over hours of updates.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.solver.tree_arrays import EMPTY, offsets, update_size

__all__ = ["CliqueChunks"]


class CliqueChunks:
    """The chunk bookkeeping of :class:`~graph_slam_backend.solver.bayes_tree.BayesTree`."""

    def clear_chunks(self) -> None:
        """Forget every chunk."""
        self.l_chunks: list[np.ndarray] = []
        self.u_chunks: list[np.ndarray] = []
        self.chunk_live = np.zeros(0, np.int64)  # floats of live cliques per chunk
        self.chunk_size = np.zeros(0, np.int64)

    def add_chunk(self, out_l: np.ndarray, out_u: np.ndarray) -> int:
        """Keep one elimination's arrays (all live); return the chunk's number."""
        self.l_chunks.append(out_l)
        self.u_chunks.append(out_u)
        size = out_l.size + out_u.size
        self.chunk_live = np.append(self.chunk_live, size)
        self.chunk_size = np.append(self.chunk_size, size)
        return len(self.l_chunks) - 1

    def gather(self, chunks: list[np.ndarray], slots: np.ndarray, starts: np.ndarray,
               sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copy ``chunks[chunk[slot]][start:start + size]`` of every slot into one array.

        Returns the offset of each slot's values in it, and the array (one gather per
        chunk involved).
        """
        off, total = offsets(sizes)
        out = np.empty(total)
        chunk = self.chunk[slots]
        copy_runs = self.kernels["copy_runs"]
        for c in np.unique(chunk).tolist():
            sel = np.flatnonzero(chunk == c)
            copy_runs(out, off[sel], chunks[c], starts[sel], sizes[sel])
        return off, out

    def _values(self, slots: np.ndarray) -> np.ndarray:
        """Return the floats each clique holds in its chunk (``L``, ``y``, ``U``, ``u``)."""
        f, s = self.nf[slots] * self.d, self.ns[slots] * self.d
        return (f + s) * f + f + update_size(s)

    def retire(self, dead: np.ndarray) -> None:
        """Mark the cliques of mask ``dead`` dead; free the chunks left without live ones.

        Their numbers are gone then: a failed elimination after this leaves a tree that
        must be rebuilt (the smoother does).
        """
        dying = np.flatnonzero(dead)
        np.subtract.at(self.chunk_live, self.chunk[dying], self._values(dying))
        self.alive[dying] = False
        for c in np.unique(self.chunk[dying]).tolist():
            if self.chunk_live[c] == 0:
                self.l_chunks[c] = self.u_chunks[c] = EMPTY

    def _release_chunks(self) -> None:
        """Move the few live cliques out of sparse chunks (empty ones are freed in :meth:`retire`).

        A chunk whose live cliques hold under half of it (the top it was made for has been
        re-eliminated since) has them copied into one new chunk, so the chunks hold at most
        twice the live tree over hours of updates (each copy moves less than it frees).
        """
        live = self.chunk_live
        sparse = np.flatnonzero((live > 0) & (2 * live < self.chunk_size))
        sparse = sparse[sparse < len(self.l_chunks) - 1]
        if sparse.size:
            self._rehome(sparse)

    def _rehome(self, chunks: np.ndarray) -> None:
        """Copy the live cliques of ``chunks`` into one new chunk; free those chunks."""
        alive = np.flatnonzero(self.alive[:self.num_slots])
        movers = alive[np.isin(self.chunk[alive], chunks)]
        f, s = self.nf[movers] * self.d, self.ns[movers] * self.d
        l_off, out_l = self.gather(self.l_chunks, movers, self.mat_off[movers], (f + s) * f + f)
        u_off, out_u = self.gather(self.u_chunks, movers, self.upd_off[movers], update_size(s))
        for c in chunks.tolist():
            self.l_chunks[c] = self.u_chunks[c] = EMPTY
        self.chunk_live[chunks] = 0
        self.chunk[movers] = self.add_chunk(out_l, out_u)
        self.mat_off[movers], self.upd_off[movers] = l_off, u_off
