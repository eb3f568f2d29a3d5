"""Which poses the incremental smoother relinearizes: a rotation step, or a long translation.

A pose-graph edge's error, at fixed rotations, is linear in the translations (2D: g2o's
component-wise retraction ``t + dt``; 3D: the right retraction ``t + R dt``): a translation
step adds no error to the linear model; the Jacobians depend on the rotations and, through
the rotation columns only, on the edges' relative translations.  A pose is relinearized
when a rotation component of its ``delta`` is over the threshold (iSAM2's test) or a
translation component is over ``translation_factor`` times it.

A long loop's closure moves the far poses together, by its lever arm: their translation
steps are large, their rotation steps small, and iSAM2's single threshold
(``translation_factor`` 1) relinearizes them all (``bench/README.md``, "Issue 24: the top's
size").  What the larger translation bound costs: the tree's linearization point ``theta``
stands further from the estimate, and what is read from the tree at ``theta`` (the gate's
pair covariances, :mod:`~graph_slam_backend.solver.tree_marginals`) differs from the same
at the estimate by first order in that distance.  A test on each edge's relative
translation (``w_j - w_i``, ``w`` the world-frame step) was tried and dropped: it flags the
edges between a pose just relinearized and its neighbour not yet, and spreads along the
chain (as many relinearizations as iSAM2's test on the same stream).
"""

from __future__ import annotations

import numpy as np

__all__ = ["largest_components", "over_threshold"]


def largest_components(delta: np.ndarray) -> np.ndarray:
    """Return each row's largest ``|delta|`` component (0 for none; NaN where one is NaN).

    ``np.abs(delta).max(axis=1, initial=0.0)``, exactly, a column at a time: numpy's
    reduction along a short last axis costs many times as much (``bench/README.md``, "A
    tick's O(map) work").
    """
    size = np.abs(delta)
    out = np.zeros(delta.shape[0])
    for column in range(delta.shape[1]):  # the tangent's 3 or 6 components, not poses
        np.maximum(out, size[:, column], out=out)
    return out


def over_threshold(dim: int, delta: np.ndarray, threshold: float, translation_factor: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(over, size)`` over poses: to relinearize at ``threshold``, and by how much.

    ``size`` is each pose's largest rotation component or translation component over
    ``translation_factor`` (what orders the poses when their count is capped); ``over`` is
    ``size > threshold``.  ``translation_factor`` 1: iSAM2's test, every component against
    ``threshold`` (bit for bit ``largest_components(delta) > threshold``).
    """
    size = largest_components(delta[:, dim:])
    translation = largest_components(delta[:, :dim])
    if translation_factor != 1.0:
        translation /= translation_factor
    np.maximum(size, translation, out=size)
    return size > threshold, size
