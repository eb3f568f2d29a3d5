"""Where new poses start: a few Gauss-Newton iterations over them alone, the rest held.

An incremental update linearizes new poses at the values it is given, in the back-end the
odometry since the last estimate.  After a stretch of drift, those disagree with the loop
closures into the mapped part by far more than one Gauss-Newton step repairs, and the whole
tree pays: the first round leaves chi2 several times above the optimum, the correction
spreads, most poses are relinearized and a second round re-eliminates them again
(streaming sphere2500, a tick per 100 poses: chi2 1.8e5 with the new poses, 2.9e3 after
the first round, 588 after the second).

:func:`place_new_poses` solves the small problem first: the new poses as variables, the
poses their edges reach held at the current estimate, the same robust kernels, by the
batch optimizer.  The new poses then start where the mapped part and their own odometry
put them, and the update corrects the map as a whole.  The held poses are not touched, and
the optimum of the whole graph is not changed: only where Gauss-Newton starts.
"""

from __future__ import annotations

import numpy as np

from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.solver.kernels import RobustKernels
from graph_slam_backend.solver.optimizer import SolverConfig, optimize

__all__ = ["place_new_poses"]


def place_new_poses(graph: PoseGraph, estimate: np.ndarray, new: np.ndarray,
                    kernels: RobustKernels, iterations: int
                    ) -> tuple[np.ndarray, float] | None:
    """Return the new poses placed against the others, or ``None`` when nothing is to do.

    Parameters
    ----------
    graph
        The whole graph (its edges and fixed poses; its pose values are not read).
    estimate
        The current estimate of every pose, ``(N, pose_size)``; the new ones' initial
        values.
    new
        Indices of the free new poses.
    kernels
        The robust kernels of the whole problem.
    iterations
        Most Gauss-Newton iterations (the batch optimizer's, damped when one climbs).

    Returns
    -------
    tuple or None
        ``(poses, drop)``: the placed poses ``(len(new), pose_size)`` in the order of
        ``new``, and how much the cost of the whole graph fell (that of the edges at the
        new poses: no other changed).  ``None`` when no edge links a new pose to a held
        one, or the iterations did not lower the cost.
    """
    is_new = np.zeros(graph.num_poses, bool)
    is_new[new] = True
    i, j = graph.edge_i, graph.edge_j
    edges = np.flatnonzero(is_new[i] | is_new[j])
    poses = np.unique(np.concatenate([i[edges], j[edges]]))
    held = ~is_new[poses] | graph.fixed[poses]
    if not (iterations > 0 and new.size and held.any()):
        return None
    index = np.full(graph.num_poses, -1, np.int64)
    index[poses] = np.arange(poses.size)
    local = PoseGraph(graph.dim)
    local.add_poses(estimate[poses], fixed=held)
    local.add_edges(index[i[edges]], index[j[edges]], graph.measurements[edges],
                    graph.information[edges], graph.edge_kind[edges], check_definite=False)
    result = optimize(local, SolverConfig(max_iterations=iterations, initialization="none",
                                          kernels=kernels))
    placed = result.poses[index[new]]
    if not (np.isfinite(placed).all() and result.chi2_final <= result.chi2_initial):
        return None
    return placed, float(result.chi2_initial - result.chi2_final)
