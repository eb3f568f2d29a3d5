"""A Bayes tree over pose blocks: partial re-elimination of the top, cached subtrees below.

The square-root information ``L`` of a linearized pose graph is stored clique by clique
(supernodes of consecutive columns, :mod:`~graph_slam_backend.solver.tree_elimination`).  Each
clique keeps its factor rows ``[L11; L21]``, its forward solution ``y`` and its *update*
``(U, u)``: the Schur complement of its whole subtree onto its separator, which is what a
multifrontal factorization passes to the parent.  Every factor (edge) is assembled, whole,
at the clique of its first-eliminated pose.

:meth:`BayesTree.eliminate` takes the poses whose factors changed (new poses, poses of new
or removed edges, relinearized poses).  Their cliques and all their ancestors are removed;
the subtrees hanging below them (*orphans*) are kept, their updates still exact because no
factor in them changed.  The removed top is re-ordered (AMD, with the constrained poses
last: the smoother names only the newest, whose root clique holds its marginal), and
re-eliminated from the factors whose poses all lie in it plus the orphans' cached updates,
as iSAM2 does (Kaess et al. 2012).  :meth:`BayesTree.solve` back-substitutes the whole tree,
or only the re-eliminated top and the kept subtrees whose separator's solution moved
(iSAM2's partial update, :mod:`~graph_slam_backend.solver.tree_solve`).

Only values of ``H`` and ``b`` enter; :mod:`~graph_slam_backend.solver.incremental` decides
what changed and linearizes.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.graph.growable import GrowableArray
from graph_slam_backend.solver import tree_elimination, tree_solve
from graph_slam_backend.solver.clique_chunks import CliqueChunks
from graph_slam_backend.solver.kernel_dispatch import compiled
from graph_slam_backend.solver.linear_solvers import NotPositiveDefiniteError
from graph_slam_backend.solver.ordering import pose_ordering
from graph_slam_backend.solver.tree_arrays import (
    FactorBlocks,
    TreeStats,
    csc,
    depths,
    group_pointers,
    lower_blocks,
    offsets,
    pointers,
    ranges,
    update_size,
)

__all__ = ["BayesTree", "tree_kernels"]

_KERNELS = ("symbolic_structure", "elimination_tree", "postorder", "find_cliques",
            "factor_cliques", "copy_runs")
_SOLVE_KERNELS = ("back_substitute", "wildfire_substitute")


def tree_kernels() -> dict[str, object]:
    """Return the tree kernels: the compiled loops when they are in use, else plain Python."""
    module = compiled()
    out = {name: getattr(tree_elimination if module is None else module, name)
           for name in _KERNELS}
    out.update({name: getattr(tree_solve if module is None else module, name)
                for name in _SOLVE_KERNELS})
    return out


class BayesTree(CliqueChunks):
    """The cliques of a factored pose graph, for poses ``0..N-1`` with ``d`` scalars each.

    Parameters
    ----------
    d
        Tangent size (3 in 2D, 6 in 3D).
    max_frontal
        Most poses per clique (relaxed supernodes along chains of odometry).
    relax
        Extra zero rows a merge into a clique may add (see ``find_cliques``).
    """

    _SLOT_FIELDS = ("parent", "nf", "ns", "var_off", "mat_off", "chunk", "upd_off",
                    "first_child", "next_sibling")
    _LINK_FIELDS = ("parent", "first_child", "next_sibling")  # slots, renumbered on compaction
    compact_slack = 1024  # dead slots are dropped once they outnumber 3x the live ones + this

    def __init__(self, d: int, max_frontal: int = 64, relax: int = 2) -> None:
        self.d = int(d)
        self.max_frontal = int(max_frontal)
        self.relax = int(relax)
        self.kernels = tree_kernels()
        self.clear()

    def clear(self) -> None:
        """Forget every clique (the next elimination starts from scratch)."""
        self.var_clique = np.zeros(0, np.int64)  # per pose: its clique slot, -1: none
        self.num_slots = 0
        self.alive = np.zeros(0, bool)
        for name in self._SLOT_FIELDS:
            setattr(self, name, np.zeros(0, np.int64))
        self.var_pool = GrowableArray((), np.int64)  # per clique: frontal, separator poses
        self.clear_chunks()
        self.live_entries = 0
        self.fresh_from = 0  # slots from here on were made since the last solve

    # ------------------------------------------------------------------ queries
    def resize(self, num_poses: int) -> None:
        """Make room for poses up to ``num_poses`` (new ones have no clique yet)."""
        grow = num_poses - self.var_clique.shape[0]
        if grow > 0:
            self.var_clique = np.concatenate([self.var_clique, np.full(grow, -1, np.int64)])

    @property
    def factor_entries(self) -> int:
        """Scalars held in the live cliques' ``[L11; L21]`` (the fill of the tree)."""
        return self.live_entries

    def affected(self, poses: np.ndarray) -> np.ndarray:
        """Return a mask over slots: the cliques of ``poses`` and all their ancestors."""
        mask = np.zeros(self.num_slots, bool)
        slots = np.unique(self.var_clique[poses])
        stack = slots[slots >= 0].tolist()
        parent = self.parent
        while stack:  # walks only the removed top: as many steps as cliques in it
            s = stack.pop()
            if mask[s]:
                continue
            mask[s] = True
            p = parent[s]
            if p >= 0 and not mask[p]:
                stack.append(int(p))
        return mask

    def frontal_poses(self, slots: np.ndarray) -> np.ndarray:
        """Return the frontal poses of ``slots``, concatenated."""
        return self.var_pool.view()[ranges(self.var_off[slots], self.nf[slots])]

    def root_marginal(self, pose: int) -> np.ndarray | None:
        """Return the covariance of ``pose`` when it is the last frontal pose of a root."""
        if pose >= self.var_clique.shape[0]:
            return None
        slot = int(self.var_clique[pose])
        d = self.d
        if slot < 0 or self.ns[slot] or self.parent[slot] >= 0:
            return None
        nf = int(self.nf[slot])
        if int(self.var_pool.view()[self.var_off[slot] + nf - 1]) != pose:
            return None
        f = nf * d
        at = self.mat_off[slot]
        l11 = self.l_chunks[self.chunk[slot]][at:at + f * f].reshape(f, f)
        block = l11[f - d:, f - d:]
        inverse = np.linalg.inv(block)
        return inverse.T @ inverse

    # -------------------------------------------------------------- elimination
    def eliminate(self, marked: np.ndarray, free: np.ndarray, factors_in, constrained: np.ndarray
                  ) -> TreeStats:
        """Re-eliminate the cliques of ``marked`` poses and their ancestors.

        Parameters
        ----------
        marked
            Free poses whose factors changed (or that are new).
        free
            Mask over all poses: not fixed.
        factors_in
            ``factors_in(mask) -> FactorBlocks``: the linearized factors whose free poses
            all lie in ``mask`` (a mask over poses).
        constrained
            Poses to order last, in this order (the smoother's newest pose: its clique is
            then a root, which holds its marginal).
        """
        self.resize(free.shape[0])
        dead = self.affected(marked)
        top = np.zeros(free.shape[0], bool)
        top[self.frontal_poses(np.flatnonzero(dead))] = True
        top[marked] = True
        top &= free
        poses = np.flatnonzero(top)
        parent = self.parent[:self.num_slots]
        live = self.alive[:self.num_slots] & ~dead
        orphans = np.flatnonzero(live & (parent >= 0) & dead[np.maximum(parent, 0)])
        blocks = factors_in(top)
        separators = self._orphan_separators(orphans)
        order = self._order(poses, blocks, separators, constrained)
        stats = TreeStats(poses=int(poses.size), orphans=int(orphans.size))
        self._eliminate_top(order, blocks, orphans, separators, dead, stats)
        return stats

    def _orphan_separators(self, orphans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(ptr, poses)`` of the orphans' separators."""
        sizes = self.ns[orphans]
        poses = self.var_pool.view()[ranges(self.var_off[orphans] + self.nf[orphans], sizes)]
        return pointers(sizes), poses

    def _order(self, poses: np.ndarray, blocks: FactorBlocks,
               separators: tuple[np.ndarray, np.ndarray], constrained: np.ndarray
               ) -> np.ndarray:
        """Order the top's poses: AMD, then the constrained ones last, in their own order."""
        n = poses.size
        index = np.full(self.var_clique.shape[0], -1, np.int64)
        index[poses] = np.arange(n)
        pair = blocks.pose_j >= 0
        rows = [index[blocks.pose_i[pair]]]
        cols = [index[blocks.pose_j[pair]]]
        ptr, sep = separators
        if sep.size:  # each kept subtree's separator is a clique of the top's graph
            owner = np.repeat(np.arange(ptr.size - 1), np.diff(ptr))
            starts = ptr[owner]
            sizes = np.diff(ptr)[owner]
            # a star from every separator pose to the others of its separator: the clique
            mates = ranges(starts, sizes)
            rows.append(index[np.repeat(sep, sizes)])
            cols.append(index[sep[mates]])
        order = pose_ordering(n, np.concatenate(rows), np.concatenate(cols))
        cons = index[constrained]
        cons = cons[cons >= 0]
        last = np.zeros(n, bool)
        last[cons] = True
        return poses[np.concatenate([order[~last[order]], cons])]

    def _eliminate_top(self, order: np.ndarray, blocks: FactorBlocks, orphans: np.ndarray,  # noqa: PLR0913
                       separators: tuple[np.ndarray, np.ndarray], dead: np.ndarray,
                       stats: TreeStats) -> None:
        """Symbolic and numeric elimination of the top in ``order``; splice it in."""
        k = self.kernels
        d = self.d
        n = order.size
        position = np.full(self.var_clique.shape[0], -1, np.int64)
        position[order] = np.arange(n)
        pi = position[blocks.pose_i]
        pj = np.where(blocks.pose_j >= 0, position[np.maximum(blocks.pose_j, 0)], -1)
        sep_ptr, sep_poses = separators
        sep_pos = position[sep_poses]
        sep_sizes = np.diff(sep_ptr)
        # the lower pattern of the top: factor pairs, and a star from each orphan separator's
        # first-eliminated pose to the others (its clique, once that pose is eliminated)
        pair = pj >= 0
        lo = np.concatenate([np.minimum(pi[pair], pj[pair]),
                             np.repeat(_firsts(sep_pos, sep_ptr), sep_sizes)])
        hi = np.concatenate([np.maximum(pi[pair], pj[pair]), sep_pos])
        order, lo, hi, position, pi, pj, sep_pos = self._postordered(
            n, lo, hi, order, position, pi, pj, sep_pos)
        ptr, idx = csc(n, lo, hi)
        parent, sptr, sidx = k["symbolic_structure"](n, ptr, idx)
        count = np.diff(sptr)
        clique_of, first = k["find_cliques"](parent, count, self.max_frontal, self.relax)
        ncl = first.size
        last = np.append(first[1:], n) - 1
        cparent = np.where(parent[last] >= 0, clique_of[np.maximum(parent[last], 0)], -1)
        cl_sep_ptr = sptr[last]
        cl_sep_len = count[last]
        csep_ptr = pointers(cl_sep_len)
        csep_idx = sidx[ranges(cl_sep_ptr, cl_sep_len)]
        # every factor at the clique of its first-eliminated pose
        col = np.where(pj >= 0, np.minimum(pi, pj), pi)
        fclique = clique_of[col]
        blk_row, blk_col, blk_val, blk_clique = lower_blocks(blocks, pi, pj, fclique)
        sort = np.argsort(blk_clique, kind="stable")
        blk_ptr = group_pointers(blk_clique, ncl)
        vec_pos = np.concatenate([pi, pj[pj >= 0]])
        vec_val = np.concatenate([-blocks.gi, -blocks.gj[pj >= 0]])
        vec_clique = np.concatenate([fclique, fclique[pj >= 0]])
        vsort = np.argsort(vec_clique, kind="stable")
        # the orphans, each at the clique of its first-eliminated separator pose
        oclique = clique_of[_firsts(sep_pos, sep_ptr)]
        osort = np.argsort(oclique, kind="stable")
        orph_ptr = group_pointers(oclique, ncl)
        osizes = sep_sizes[osort]
        osep_ptr = pointers(osizes)
        osep_pos = sep_pos[ranges(sep_ptr[:-1][osort], osizes)]
        nf = last - first + 1
        f, s = nf * d, cl_sep_len * d
        l_off, l_size = offsets((f + s) * f + f)
        u_off, u_size = offsets(update_size(s))
        orph_off, orph_pool = self._gather_updates(orphans[osort])
        self.retire(dead)  # before the new top's arrays exist: the peak holds one top, not two
        try:
            out_l, out_u = k["factor_cliques"](
                d, first, last, csep_ptr, csep_idx, cparent,
                blk_ptr, blk_row[sort], blk_col[sort], np.ascontiguousarray(blk_val[sort]),
                group_pointers(vec_clique, ncl), vec_pos[vsort],
                np.ascontiguousarray(vec_val[vsort]),
                orph_ptr, osep_ptr, osep_pos, orph_off, osizes, orph_pool,
                l_off, l_size, u_off, u_size)
        except np.linalg.LinAlgError as exc:
            raise NotPositiveDefiniteError(f"a clique's front is not positive definite: {exc}") \
                from exc
        self._splice(order, first, nf, cl_sep_len, csep_idx, cparent, out_l, l_off, out_u, u_off,
                     orphans[osort], oclique[osort])
        stats.cliques = int(ncl)
        stats.factor_entries = int(((f + s) * f).sum())

    def _postordered(self, n, lo, hi, order, position, pi, pj, sep_pos):  # noqa: ANN001, ANN202
        """Relabel the top by a postorder of its elimination tree (cliques are runs then)."""
        keep = lo != hi
        ptr, idx = csc(n, hi[keep], lo[keep])  # by rows: what elimination_tree takes
        post = self.kernels["postorder"](self.kernels["elimination_tree"](n, ptr, idx))
        relabel = np.empty(n, np.int64)
        relabel[post] = np.arange(n)
        order = order[post]
        position = np.full(position.shape[0], -1, np.int64)
        position[order] = np.arange(n)
        lo2, hi2 = relabel[lo[keep]], relabel[hi[keep]]
        pi = relabel[pi]
        pj = np.where(pj >= 0, relabel[np.maximum(pj, 0)], -1)
        return (order, np.minimum(lo2, hi2), np.maximum(lo2, hi2), position, pi, pj,
                relabel[sep_pos])

    def _gather_updates(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copy the cached updates ``U, u`` of ``slots`` into one array; return offsets too."""
        s = self.ns[slots] * self.d
        return self.gather(self.u_chunks, slots, self.upd_off[slots], update_size(s))

    def _splice(self, order, first, nf, ns, csep_idx, cparent, out_l, l_off, out_u, u_off,  # noqa: ANN001, PLR0913
                orphans, oclique) -> None:
        """Put the new cliques in (the dead ones are retired); hang the orphans below them."""
        ncl = first.size
        base = self.num_slots
        self._grow_slots(ncl)
        slots = base + np.arange(ncl)
        frontal = order[ranges(first, nf)]
        sep = order[csep_idx]
        # per clique: frontal poses then separator poses
        counts = nf + ns
        var_vals = np.empty(int(counts.sum()), np.int64)
        var_start = np.zeros(ncl, np.int64)
        np.cumsum(counts[:-1], out=var_start[1:])
        var_vals[ranges(var_start, nf)] = frontal
        var_vals[ranges(var_start + nf, ns)] = sep
        voff = self.var_pool.size
        self.var_pool.append(var_vals)
        self.parent[slots] = np.where(cparent >= 0, base + cparent, -1)
        self.nf[slots], self.ns[slots] = nf, ns
        self.var_off[slots] = voff + var_start
        self.mat_off[slots] = l_off
        self.upd_off[slots] = u_off
        self.chunk[slots] = self.add_chunk(out_l, out_u)
        self.alive[slots] = True
        self.parent[orphans] = base + oclique
        self.first_child[slots] = -1  # a new top's roots have no siblings: no stale links
        self.next_sibling[slots] = -1
        inner = cparent >= 0
        tree_solve.link_children(self.first_child, self.next_sibling,
                                 np.concatenate([slots[inner], orphans]),
                                 np.concatenate([base + cparent[inner], base + oclique]))
        self.fresh_from = min(self.fresh_from, base)
        self.var_clique[frontal] = np.repeat(slots, nf)
        self._release_chunks()
        if self.num_slots > 4 * int(self.alive.sum()) + self.compact_slack:
            self._compact()
        self.live_entries = int(self._entries()[self.alive].sum())

    def _entries(self) -> np.ndarray:
        f = self.nf * self.d
        return (f + self.ns * self.d) * f

    def _grow_slots(self, count: int) -> None:
        need = self.num_slots + count
        if need > self.alive.shape[0]:
            size = max(2 * self.alive.shape[0], need, 64)
            self.alive = np.concatenate([self.alive, np.zeros(size - self.alive.shape[0], bool)])
            for name in self._SLOT_FIELDS:
                old = getattr(self, name)
                setattr(self, name, np.concatenate([old, np.zeros(size - old.shape[0], np.int64)]))
        self.num_slots = need

    def _compact(self) -> None:
        """Drop dead cliques' slots and their pose lists (renumbering the live slots)."""
        live = np.flatnonzero(self.alive[:self.num_slots])
        n = live.size
        renumber = np.full(self.num_slots, -1, np.int64)
        renumber[live] = np.arange(n)
        counts = self.nf[live] + self.ns[live]
        self.var_pool.replace(self.var_pool.view()[ranges(self.var_off[live], counts)])
        for name in self._SLOT_FIELDS:
            field = getattr(self, name)
            field[:n] = field[live]
        for name in self._LINK_FIELDS:
            field = getattr(self, name)[:n]
            field[:] = np.where(field >= 0, renumber[np.maximum(field, 0)], -1)
        self.fresh_from = int(np.count_nonzero(self.alive[:self.fresh_from]))
        self.var_off[:n] = offsets(counts)[0]
        self.alive[:] = False
        self.alive[:n] = True
        self.num_slots = n
        self.var_clique = np.where(self.var_clique >= 0,
                                   renumber[np.maximum(self.var_clique, 0)], -1)

    # ----------------------------------------------------------------- solving
    def top_down(self) -> np.ndarray:
        """Return the live slots, every parent before its children (by depth)."""
        live = np.flatnonzero(self.alive[:self.num_slots])
        depth = depths(self.parent[:self.num_slots])
        return live[np.argsort(depth[live], kind="stable")]

    def solve(self, delta: np.ndarray, threshold: float = 0.0) -> int:
        """Back-substitute into ``delta`` ``(N, d)`` in place; return the cliques solved.

        ``threshold`` 0 (or a tree made whole since the last solve): every clique.  Else
        the cliques made since the last solve and, below them, the kept ones while their
        separator's ``delta`` moves by more than ``threshold``
        (:func:`~graph_slam_backend.solver.tree_solve.wildfire_substitute`); the others keep
        the ``delta`` they hold.  Fixed poses are not written (keep them 0).
        """
        args = (self.nf, self.ns, self.var_off, self.chunk, self.mat_off,
                self.var_pool.view(), self.l_chunks, delta)
        if threshold <= 0.0 or self.fresh_from == 0:
            order = self.top_down()
            self.kernels["back_substitute"](self.d, order, *args)
            solved = order.size
        else:
            fresh = np.arange(self.fresh_from, self.num_slots)
            roots = fresh[self.alive[fresh] & (self.parent[fresh] < 0)]
            solved = self.kernels["wildfire_substitute"](
                self.d, roots, self.fresh_from, self.first_child, self.next_sibling, *args,
                np.zeros(delta.shape[0], np.uint8), float(threshold))
        self.fresh_from = self.num_slots
        return int(solved)


def _firsts(positions: np.ndarray, ptr: np.ndarray) -> np.ndarray:
    """Return the first-eliminated (lowest) position of each run ``ptr[k]:ptr[k+1]``."""
    return np.minimum.reduceat(positions, ptr[:-1]) if positions.size else positions
