"""Perceptual aliasing: a group of wrong loop closures that agree with each other.

A front-end that mistakes one corridor for another matches a whole stretch of the
trajectory to a place that is off by one rigid transform ``T`` (a shift of 1-3 m, a turn of
90 degrees): for every closure ``(i, j)`` of the stretch it reports the pose of ``j`` as if
``j`` were at ``T * X_j``, i.e. ``z' = between(X_i', T X_j)`` (plus the closure noise).  The
wrong closures are consistent with each other and with the odometry along the stretch; only
loops through the rest of the graph contradict them.

Two modes:

* ``replace``: the true closures of the stretch are replaced by the wrong ones (same pose
  pairs), so the stretch has no correct closure;
* ``add``: the wrong ones come beside the true ones, each to the older neighbour ``i + 1``
  (or ``i - 1``) of its true closure's older pose, so the two claims conflict directly.

The group is the ``length`` closures of the graph that follow each other in the order of
their newer pose (the order a front-end sends them), starting at ``start`` (a fraction of the
closures).  ``T`` turns about the centroid of the stretch's newer poses (about the vertical
axis in 3D) and then shifts by ``shift`` metres in a random horizontal direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_slam_backend.eval.simulation import perturb_measurements, simulation_sigmas
from graph_slam_backend.geometry import group, se3
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph

__all__ = ["ALIASING_MODES", "AliasingConfig", "add_aliasing_group", "aliasing_transform"]

ALIASING_MODES = ("replace", "add")


@dataclass
class AliasingConfig:
    """Settings of :func:`add_aliasing_group`.

    Attributes
    ----------
    shift : float
        Translation of the wrong place (m).
    rotation : float
        Turn of the wrong place about the stretch's centroid (rad).
    length : int
        Closures in the group (fewer if the graph has fewer after ``start``).
    mode : str
        ``"replace"`` or ``"add"`` (see the module docstring).
    start : float
        Where the group begins, as a fraction of the graph's closures in time order.
    translation_sigma, rotation_sigma : float
        Noise of the wrong measurements (m, rad), as the simulation's.
    seed : int
        Seed of the shift direction and of the noise.

    """

    shift: float = 2.0
    rotation: float = 0.0
    length: int = 100
    mode: str = "replace"
    start: float = 0.5
    translation_sigma: float = 0.05
    rotation_sigma: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate the settings."""
        if self.mode not in ALIASING_MODES:
            raise ValueError(f"mode must be one of {ALIASING_MODES}, got {self.mode!r}")
        if self.length < 1:
            raise ValueError("length must be at least 1")
        if not 0.0 <= self.start < 1.0:
            raise ValueError("start must be in [0, 1)")


def aliasing_transform(dim: int, centre: np.ndarray, shift: np.ndarray,
                       rotation: float) -> np.ndarray:
    """Return the world transform ``T``: turn by ``rotation`` about ``centre``, then ``shift``.

    ``centre`` and ``shift`` are positions (2 or 3 values); in 3D the turn is about ``z``.
    """
    lie = group(dim)
    c, s = np.zeros(3), np.zeros(3)
    c[: len(centre)], s[: len(shift)] = centre, shift
    if dim == 2:
        to_centre, turn, back = np.r_[c[:2] + s[:2], 0.0], np.array([0, 0, rotation]), \
            np.r_[-c[:2], 0.0]
    else:
        unit = np.array([0.0, 0.0, 0.0, 1.0])
        to_centre, back = np.r_[c + s, unit], np.r_[-c, unit]
        turn = np.r_[0.0, 0.0, 0.0, se3.from_rotation_vector(np.array([0, 0, rotation]))]
    return lie.compose(lie.compose(to_centre, turn), back)


def _group_edges(graph: PoseGraph, cfg: AliasingConfig) -> np.ndarray:
    """Closure edge indices of the group: ``length`` consecutive ones by newer pose."""
    loops = np.flatnonzero(graph.edge_kind == EdgeKind.LOOP_CLOSURE)
    newer = np.maximum(graph.edge_i[loops], graph.edge_j[loops])
    loops = loops[np.argsort(newer, kind="stable")]
    first = int(cfg.start * loops.size)
    return loops[first:first + cfg.length]


def add_aliasing_group(graph: PoseGraph, truth: np.ndarray, config: AliasingConfig | None = None
                       ) -> tuple[PoseGraph, np.ndarray]:
    """Return a copy of ``graph`` with one aliasing group, and the mask of its wrong edges.

    Parameters
    ----------
    graph
        A simulated graph (closures stored older -> newer, ``edge_i < edge_j``).
    truth
        Its ground truth, ``(N, pose_size)``.
    config
        The group (see :class:`AliasingConfig`).

    Returns
    -------
    tuple of PoseGraph and numpy.ndarray
        The graph, with the wrong closures appended at the end (in "replace" mode the true
        closures of the group removed), and a boolean mask over its edges, true on the
        wrong closures.

    Raises
    ------
    ValueError
        If the graph has no loop closure after ``start``.
    """
    cfg = config or AliasingConfig()
    edges = _group_edges(graph, cfg)
    if not edges.size:
        raise ValueError("the graph has no loop closure where the group should start")
    dim, lie = graph.dim, group(graph.dim)
    rng = np.random.default_rng(cfg.seed)
    older, newer = graph.edge_i[edges], graph.edge_j[edges]
    heading = rng.uniform(-np.pi, np.pi)
    shift = cfg.shift * np.array([np.cos(heading), np.sin(heading)])
    positions = truth[newer, :dim]
    transform = aliasing_transform(dim, positions.mean(axis=0), shift, cfg.rotation)
    if cfg.mode == "add":
        older = np.where(older + 1 < newer - 1, older + 1, np.maximum(older - 1, 0))
    claimed = lie.compose(np.broadcast_to(transform, truth[newer].shape), truth[newer])
    sigma = simulation_sigmas(dim, cfg.translation_sigma, cfg.rotation_sigma)
    noise = rng.normal(size=(edges.size, sigma.size)) * sigma
    wrong_z = perturb_measurements(dim, lie.between(truth[older], claimed), noise)
    out = graph.copy()
    if cfg.mode == "replace":
        out.remove_edges(edges)
    out.add_edges(older, newer, wrong_z, graph.information[edges], EdgeKind.LOOP_CLOSURE)
    mask = np.zeros(out.num_edges, dtype=bool)
    mask[out.num_edges - edges.size:] = True
    return out, mask
