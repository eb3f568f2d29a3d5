"""Pair covariances from the Bayes tree: ``Sigma_ab = (L^-1 E_a)^T (L^-1 E_b)``, no new factor.

``H = L L^T`` is the information of the free poses that the incremental smoother's
:class:`~graph_slam_backend.solver.bayes_tree.BayesTree` holds, factored clique by clique
(``[L11; L21]`` per clique), and ``E_a`` are the ``d`` unit columns of pose ``a``.  The forward
solve ``L y = E_a`` is non-zero only on the cliques from ``a``'s clique up to the root (a
clique's ``L21`` reaches only its separator, which lies in its ancestors), so a pair's
``2d x 2d`` joint covariance costs two walks up the tree, never a factorization:
:func:`tree_pair_covariances` solves the columns of every pose asked for at once, clique by
clique over the union of their paths (a Python loop over those cliques only: 2-35, median
10, per screened tick of the 10k-keyframe 3D scale drive, whose tree is at most 18 cliques
deep), each step one triangular solve and one product over the columns whose path passes
there.

What it is the covariance of
----------------------------
* **Gauge**: the smoother's fixed poses (the graph's, or its first pose), as
  :func:`~graph_slam_backend.solver.marginals.pair_covariances`; their rows and columns are
  zero.
* **Linearization point**: the smoother's ``theta`` (not the estimate ``theta [+] delta``,
  whose ``delta`` is below ``relinearize_threshold`` wherever it was not relinearized), with
  the robust-kernel weights its factors were linearized with, when kernels are on.  The
  reference linearizes the whole graph at the estimate with full weights.  For the screen
  (:func:`~graph_slam_backend.solver.consistency.screen_closures`) that is acceptable: a
  kernel weight is at most 1, so the tree's ``H`` is at most the reference's and its
  covariance at least as large: the innovation distance can only come out smaller, the
  screen more lenient, never stricter; and the screen rejects only clear refutations, over
  ``SCREEN_FACTOR x max_error`` (random wrong closures score 35-370, true ones 1-4), where a
  first-order change of the linearization point does not move a decision.  Whatever it lets
  through still meets the gate after the solve.

New poses not in the tree yet
-----------------------------
At screen time the keyframes added since the last update are not in the tree.
:func:`screen_pair_covariances` does not update the smoother first (that would change
what the run then does, and cost an update: its back-substitution and cost are O(map)); it
propagates the tree's marginals through the new edges, exactly: when the graph without the
candidates is the smoother's graph plus new free poses each reached by exactly one new edge
from an earlier pose (odometry: a chain, or any forest), the new poses do not change the
old poses' marginal (integrating a pose out of its one factor leaves a constant), and a new
pose ``b`` with parent ``p`` is the linear Gaussian ``db = T_b dp + S_b xi_b``, ``T_b = -B^-1
A``, ``S_b S_b^T = B^-1 Omega^-1 B^-T`` (``A, B`` the edge's Jacobians at the graph's estimate,
``b`` its ``j``; the roles swap when ``b`` is ``i``).  Pointer doubling over the new poses
(``log2`` of the longest chain rounds, all poses at once) composes these into ``db = M_b dt +
G_b xi`` from its attachment pose ``t`` in the tree.  Anything else (a candidate the
smoother already holds, a new edge between old poses, a stale or failed smoother, too many
new poses for ``G``) returns ``None``: the caller takes the reference.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.optimizer import gauge_fixed
from graph_slam_backend.solver.residuals import edge_terms
from graph_slam_backend.solver.tree_arrays import group_pointers

if TYPE_CHECKING:
    from graph_slam_backend.solver.bayes_tree import BayesTree
    from graph_slam_backend.solver.incremental import IncrementalSmoother

__all__ = ["MAX_NOISE_ENTRIES", "screen_pair_covariances", "smoother_pair_covariances",
           "tree_pair_covariances"]

MAX_NOISE_ENTRIES = 4_000_000
"""Most entries of the new poses' noise factors ``G`` (``(n d)^2``: 333 new 3D poses, 666
2D); more, and :func:`screen_pair_covariances` leaves the pairs to the reference."""


def tree_columns(tree: BayesTree, poses: np.ndarray) -> np.ndarray:
    """Return ``Y = L^-1 E`` of free tree ``poses``, ``(R, len(poses), d)`` over shared rows.

    ``Y[:, u].T @ Y[:, v]`` is the covariance block of ``poses[u]`` and ``poses[v]``; the
    ``R`` rows are the scalars of the cliques on the union of their paths to the root.
    """
    from scipy.linalg import solve_triangular  # here: slow to import

    d = tree.d
    u = poses.size
    if not u:
        return np.zeros((0, 0, d))
    # the paths, one level a step (as many steps as the deepest path is long)
    cliques, owners, levels = [], [], []
    frontier, owner, level = tree.var_clique[poses], np.arange(u), 0
    while frontier.size:
        cliques.append(frontier)
        owners.append(owner)
        levels.append(np.full(frontier.size, level))
        up = tree.parent[frontier]
        keep = up >= 0
        frontier, owner, level = up[keep], owner[keep], level + 1
    clique, owner, level = (np.concatenate(x) for x in (cliques, owners, levels))
    depth = np.bincount(owner, minlength=u)[owner] - 1 - level  # below the root
    path, first = np.unique(clique, return_index=True)
    path = path[np.argsort(-depth[first], kind="stable")]  # children before parents
    where = np.empty(tree.num_slots, np.int64)
    where[path] = np.arange(path.size)
    f = tree.nf[path] * d
    row0 = np.zeros(path.size + 1, np.int64)
    np.cumsum(f, out=row0[1:])
    frontal = tree.frontal_poses(path)  # in path order: their rows are consecutive
    sort = np.argsort(frontal)
    frontal_sorted = frontal[sort]

    def rows(p: np.ndarray) -> np.ndarray:
        """Scalar rows of poses ``p`` (each in a clique of the path)."""
        first_row = sort[np.searchsorted(frontal_sorted, p)] * d
        return (first_row[:, None] + np.arange(d)).reshape(-1)

    y = np.zeros((int(row0[-1]), u * d))
    y[rows(poses), np.arange(u * d)] = 1.0
    # the columns whose path passes each clique
    by_clique = np.argsort(where[clique], kind="stable")
    col_ptr = group_pointers(where[clique], path.size)
    col_owner = owner[by_clique]
    pool = tree.var_pool.view()
    for k, c in enumerate(path.tolist()):
        fk, s = int(f[k]), int(tree.ns[c]) * d
        cols = (col_owner[col_ptr[k]:col_ptr[k + 1], None] * d + np.arange(d)).reshape(-1)
        at = int(tree.mat_off[c])
        block = tree.l_chunks[tree.chunk[c]][at:at + (fk + s) * fk].reshape(fk + s, fk)
        top = slice(int(row0[k]), int(row0[k + 1]))
        x = solve_triangular(block[:fk], y[top, cols], lower=True, check_finite=False)
        y[top, cols] = x
        if s:
            sep = pool[int(tree.var_off[c] + tree.nf[c]):][:int(tree.ns[c])]
            y[np.ix_(rows(sep), cols)] -= block[fk:] @ x
    return y.reshape(-1, u, d)


def _gram(y: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return ``Y[:, a[k]].T @ Y[:, b[k]]`` for every ``k``, zero where an index is ``-1``."""
    d = y.shape[2]
    out = np.zeros((a.size, d, d))
    live = (a >= 0) & (b >= 0)
    if live.any():
        out[live] = np.einsum("rkd,rke->kde", y[:, a[live]], y[:, b[live]], optimize=True)
    return out


def _pairs(tree: BayesTree, free: np.ndarray, ends: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """Return the tree's columns of the free ``ends`` and each end's column (-1: fixed)."""
    mine = ends[free[ends]]
    need = np.unique(mine)
    if need.size and (tree.var_clique[need] < 0).any():
        return None  # a free pose outside the tree: not what the tree factors
    column = np.full(ends.size, -1, np.int64)
    column[free[ends]] = np.searchsorted(need, mine)
    return tree_columns(tree, need), column


def tree_pair_covariances(tree: BayesTree, fixed: np.ndarray, pose_i: np.ndarray,
                          pose_j: np.ndarray) -> np.ndarray | None:
    """Return the joint covariances ``(K, 2d, 2d)`` of pose pairs held by the tree.

    ``[[S_ii, S_ij], [S_ji, S_jj]]`` of ``H^-1`` (module docstring), zero rows and columns
    for the ``fixed`` poses; ``None`` when a free pose is not in the tree.
    """
    pose_i = np.asarray(pose_i, np.int64).reshape(-1)
    pose_j = np.asarray(pose_j, np.int64).reshape(-1)
    got = _pairs(tree, ~np.asarray(fixed, bool), np.concatenate([pose_i, pose_j]))
    if got is None:
        return None
    y, column = got
    a, b = column[:pose_i.size], column[pose_i.size:]
    return _assemble(_gram(y, a, a), _gram(y, a, b), _gram(y, b, b))


def smoother_pair_covariances(smoother: IncrementalSmoother, pose_i: np.ndarray,
                              pose_j: np.ndarray) -> np.ndarray | None:
    """Return the joint covariances ``(K, 2d, 2d)`` of pose pairs in the smoother's own graph.

    The graph of its enabled edges, from its tree (:func:`tree_pair_covariances`), when the
    tree factors that graph at ``theta`` (the smoother's ``tree_current``) at full weight:
    ``None`` when it does not, or when an enabled edge's robust-kernel weight is not 1 (the
    reference, :func:`~graph_slam_backend.solver.marginals.pair_covariances`, weighs every
    edge fully).  The reference linearizes at the estimate ``theta [+] delta``: a
    difference of first order in ``delta``, which the gate's innovation test after the
    solve (:mod:`~graph_slam_backend.backend.optimization.smoother_link`) keeps away from its
    decisions.
    """
    sm = smoother
    if not sm.tree_current or (sm.weights[sm.enabled] != 1.0).any():
        return None
    return tree_pair_covariances(sm.tree, sm.fixed, pose_i, pose_j)


def _assemble(sii: np.ndarray, sij: np.ndarray, sjj: np.ndarray) -> np.ndarray:
    out = np.block([[sii, sij], [np.swapaxes(sij, 1, 2), sjj]])
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _hanging(graph: PoseGraph, fixed: np.ndarray, held: int, new_edges: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray] | None:
    """Return the new free poses and their one edge to an earlier pose, or ``None``.

    ``None`` unless every new edge's later pose is a new free pose and every new free pose
    is the later pose of exactly one of them (a forest hanging from the held poses).
    """
    new = held + np.flatnonzero(~fixed[held:])
    later = np.maximum(graph.edge_i[new_edges], graph.edge_j[new_edges])
    earlier = np.minimum(graph.edge_i[new_edges], graph.edge_j[new_edges])
    if (later < held).any() or fixed[later].any() or (earlier == later).any():
        return None
    if later.size != new.size or not np.array_equal(np.sort(later), new):
        return None
    return new, new_edges[np.argsort(later, kind="stable")]


def _transports(graph: PoseGraph, new: np.ndarray, parent_edge: np.ndarray, cross: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Return each new pose's attachment ``t``, ``M`` and noise (``G``, else ``P = G G^T``).

    ``db = M db_t + G xi`` (module docstring); ``G`` is ``(n, d, n d)`` with ``cross``
    (pairs of two new poses need it), else the noise covariance ``(n, d, d)``.
    """
    d = graph.tangent_size
    i, j = graph.edge_i[parent_edge], graph.edge_j[parent_edge]
    _, a, b = edge_terms(graph.dim, graph.poses, i, j, graph.measurements[parent_edge], True)
    child_is_j = (j == new)[:, None, None]
    own, other = np.where(child_is_j, b, a), np.where(child_is_j, a, b)
    try:
        root = np.linalg.cholesky(np.linalg.inv(graph.information[parent_edge]))
        step = -np.linalg.solve(own, other)
        noise = np.linalg.solve(own, root)
    except np.linalg.LinAlgError:
        return None
    n = new.size
    earlier = np.where(j == new, i, j)
    jump = np.searchsorted(new, earlier)
    jump = np.where((jump < n) & (new[np.minimum(jump, n - 1)] == earlier), jump, -1)
    attach = np.where(jump < 0, earlier, -1)
    if cross:
        g = np.zeros((n, d, n * d))
        g.reshape(n, d, n, d)[np.arange(n), :, np.arange(n), :] = noise
    else:
        g = noise @ np.swapaxes(noise, 1, 2)
    while (jump >= 0).any():  # pointer doubling: log2 of the longest chain rounds
        sel = np.flatnonzero(jump >= 0)
        up = jump[sel]
        if cross:
            g[sel] = g[sel] + step[sel] @ g[up]
        else:
            g[sel] = g[sel] + step[sel] @ g[up] @ np.swapaxes(step[sel], 1, 2)
        step[sel] = step[sel] @ step[up]
        attach[sel] = attach[up]
        jump[sel] = jump[up]
    return attach, step, g


def screen_pair_covariances(smoother: IncrementalSmoother, graph: PoseGraph,
                            candidates: np.ndarray, pose_i: np.ndarray, pose_j: np.ndarray
                            ) -> np.ndarray | None:
    """Return the joint covariances ``(K, 2d, 2d)`` of pose pairs, ``graph`` without ``candidates``.

    ``graph`` holds the smoother's graph as its prefix (poses and edges), plus the poses
    and edges since its last update; ``candidates`` are the new loop closures (edge
    indices).  The tree's factorization gives the held poses' part, the new poses hang from
    it (module docstring).  ``None`` when that is not exact (also when the tree does not
    factor the held graph at ``theta``: the smoother's ``tree_current``): the caller then
    takes a factorization of the graph
    (:func:`~graph_slam_backend.solver.innovation.innovation_distances` without ``joint``).
    """
    sm = smoother
    held, m = sm.num_poses, sm.num_edges
    candidates = np.asarray(candidates, np.int64).reshape(-1)
    if (not sm.tree_current or not held or held > graph.num_poses or m > graph.num_edges
            or (candidates < m).any() or not sm.enabled.all()):
        return None
    fixed = gauge_fixed(graph)
    if not np.array_equal(fixed[:held], sm.fixed):
        return None
    new_edges = np.setdiff1d(np.arange(m, graph.num_edges), candidates)
    hanging = _hanging(graph, fixed, held, new_edges)
    if hanging is None:
        return None
    new, parent_edge = hanging
    pose_i = np.asarray(pose_i, np.int64).reshape(-1)
    pose_j = np.asarray(pose_j, np.int64).reshape(-1)
    ends = np.concatenate([pose_i, pose_j])
    d, k = graph.tangent_size, pose_i.size
    is_new = (ends >= held) & ~fixed[ends]
    cross = bool((is_new[:k] & is_new[k:]).any())
    if cross and (new.size * d) ** 2 > MAX_NOISE_ENTRIES:
        return None
    attach, transport = ends.copy(), np.broadcast_to(np.eye(d), (ends.size, d, d)).copy()
    noise = None
    if new.size:
        moved = _transports(graph, new, parent_edge, cross)
        if moved is None:
            return None
        at, step, noise = moved
        local = np.searchsorted(new, ends[is_new])
        attach[is_new], transport[is_new] = at[local], step[local]
    got = _pairs(sm.tree, ~fixed, attach)
    if got is None:
        return None
    y, column = got
    a, b = column[:k], column[k:]
    ma, mb = transport[:k], transport[k:]
    ta, tb = np.swapaxes(ma, 1, 2), np.swapaxes(mb, 1, 2)
    sii, sij, sjj = ma @ _gram(y, a, a) @ ta, ma @ _gram(y, a, b) @ tb, mb @ _gram(y, b, b) @ tb
    if noise is not None:
        local = np.full(ends.size, -1, np.int64)
        local[is_new] = np.searchsorted(new, ends[is_new])
        li, lj = local[:k], local[k:]
        _add_noise(noise, cross, li, lj, sii, sij, sjj)
    return _assemble(sii, sij, sjj)


def _add_noise(noise: np.ndarray, cross: bool, li: np.ndarray, lj: np.ndarray,
               sii: np.ndarray, sij: np.ndarray, sjj: np.ndarray) -> None:
    """Add the new poses' own noise (``li``, ``lj``: their index among the new, -1: held)."""
    for local, block in ((li, sii), (lj, sjj)):
        on = local >= 0
        g = noise[local[on]]
        block[on] += g @ np.swapaxes(g, 1, 2) if cross else g
    both = (li >= 0) & (lj >= 0)
    if cross and both.any():
        sij[both] += noise[li[both]] @ np.swapaxes(noise[lj[both]], 1, 2)

