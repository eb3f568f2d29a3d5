"""The Bayes tree's back-substitution in plain Python: the whole tree, or what changed.

``L^T delta = y`` is solved clique by clique, parents first: a clique's frontal ``delta``
follows from its ``y``, its ``[L11; L21]`` and its separator's ``delta`` (its separator lies
in its ancestors).  :func:`back_substitute` solves every clique in a given order.
:func:`wildfire_substitute` is iSAM2's partial solution update (Kaess et al. 2012, "wildfire"
as GTSAM names it): after an elimination, the cliques it made (their ``y`` changed) are
solved, and a kept subtree below them only while its separator's ``delta`` moved: a kept
clique is solved when a pose of its separator changed by more than ``threshold`` in this
solve (the largest component), else it and its subtree keep their ``delta``, which
differs from the exact one by what that small change of the separator moves it.  With
``threshold`` 0 the result is the whole back-substitution's.

These are the reference and the fallback of the compiled loops in ``solve_loops.pxi``
(:mod:`~graph_slam_backend.solver.loops`; which set runs is decided by
:mod:`~graph_slam_backend.solver.kernel_dispatch`): the same operations in the same order.
Clique ``c`` holds its frontal then separator poses at ``var_pool[var_off[c]:]`` and
``[L11; L21]`` then ``y`` at ``chunks[chunk[c]][mat_off[c]:]``
(:mod:`~graph_slam_backend.solver.tree_elimination` states the storage); children are linked
lists, ``first_child[c]`` and ``next_sibling[child]`` (-1: none), kept by
:func:`link_children`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["back_substitute", "link_children", "wildfire_substitute"]


def _solve_clique(d, c, nf, ns, var_off, chunk, mat_off, var_pool, chunks, delta):  # noqa: ANN001, ANN202, PLR0913
    """Return clique ``c``'s frontal solution ``x`` (``nf[c] * d``) at its separator's delta."""
    pool = chunks[chunk[c]]
    f = nf[c] * d
    s = ns[c] * d
    m = f + s
    o = mat_off[c]
    rhs = np.empty(f)
    for i in range(f):
        rhs[i] = pool[o + m * f + i]
    v0 = var_off[c]
    for k in range(ns[c]):
        pose = var_pool[v0 + nf[c] + k]
        for t in range(d):
            xs = delta[pose, t]
            if xs != 0.0:
                row = o + (f + k * d + t) * f
                for i in range(f):
                    rhs[i] -= pool[row + i] * xs
    x = np.empty(f)
    for t in range(f - 1, -1, -1):  # L11^T x = rhs, by rows of L11 (contiguous)
        x[t] = rhs[t] / pool[o + t * f + t]
        row = o + t * f
        for i in range(t):
            rhs[i] -= pool[row + i] * x[t]
    return x


def back_substitute(d, order, nf, ns, var_off, chunk, mat_off, var_pool, chunks, delta):  # noqa: ANN001, ANN201, PLR0913
    """Solve ``L^T x = y`` clique by clique, parents first; write ``delta[pose]`` in place.

    ``order``: clique slots, every parent before its children.
    """
    for c in order:
        x = _solve_clique(d, c, nf, ns, var_off, chunk, mat_off, var_pool, chunks, delta)
        v0 = var_off[c]
        for k in range(nf[c]):
            pose = var_pool[v0 + k]
            for t in range(d):
                delta[pose, t] = x[k * d + t]
    return delta


def wildfire_substitute(d, roots, fresh_from, first_child, next_sibling, nf, ns, var_off,  # noqa: ANN001, ANN201, PLR0913
                        chunk, mat_off, var_pool, chunks, delta, changed, threshold):
    """Solve the fresh cliques and the kept ones whose separator changed; return how many.

    ``roots``: the fresh cliques without a parent; a clique is fresh when its slot is at
    least ``fresh_from`` (every ancestor of a fresh clique is fresh).  ``changed`` (per
    pose, zeros on entry) is set for the frontal poses whose ``delta`` moved by more than
    ``threshold``; ``delta`` is written in place for every clique solved.
    """
    stack = [int(r) for r in roots]
    solved = 0
    while stack:
        c = stack.pop()
        v0 = var_off[c]
        if c < fresh_from:
            moved = False
            for k in range(ns[c]):
                if changed[var_pool[v0 + nf[c] + k]]:
                    moved = True
                    break
            if not moved:
                continue  # nor anything below: its children's separators lie in its own
        x = _solve_clique(d, c, nf, ns, var_off, chunk, mat_off, var_pool, chunks, delta)
        solved += 1
        for k in range(nf[c]):
            pose = var_pool[v0 + k]
            step = 0.0
            for t in range(d):
                step = max(step, abs(x[k * d + t] - delta[pose, t]))
                delta[pose, t] = x[k * d + t]
            if step > threshold:
                changed[pose] = 1
        child = first_child[c]
        while child >= 0:
            stack.append(int(child))
            child = next_sibling[child]
    return solved


def link_children(first_child: np.ndarray, next_sibling: np.ndarray, children: np.ndarray,
                  parents: np.ndarray) -> None:
    """Link ``children[k]`` below ``parents[k]``, in place; the parents had no children yet."""
    if not children.size:
        return
    order = np.argsort(parents, kind="stable")
    kids, dads = children[order], parents[order]
    same = dads[1:] == dads[:-1]
    next_sibling[kids] = -1
    next_sibling[kids[:-1][same]] = kids[1:][same]
    starts = np.concatenate([[True], ~same])
    first_child[dads[starts]] = kids[starts]
