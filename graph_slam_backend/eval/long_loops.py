"""Simulated streams with long loops at physical rates, where drift builds up between closures.

Three kinds, each a ground-truth drive sampled every ``speed * node_period`` metres, odometry
between consecutive poses and loop closures where the drive comes back to a place it passed
at least ``min_gap_m`` of travel before:

* ``corridor`` (2D): laps of a 60 x 10 m corridor loop (corners of 2 m radius) at 1.5 m/s,
  every other lap driven the other way round, 0.3 m of lateral scatter between laps.
* ``outdoor`` (2D): laps of a wavy 330 m loop around a 50 m radius at 2 m/s, 0.4 m of
  lateral scatter.
* ``garage`` (3D): a multi-level car park, 40 x 24 m floors 3 m apart, one 18 m ramp per
  floor change; the drive goes up three floors and down again, lap after lap, at 1.5 m/s.
  Closures only between poses of one floor or ramp (3D distance).

Turn rates stay below 1 rad/s.  Odometry noise is drawn from the written covariance and
integrates into drift (the first lap's end is metres off); closures are scan-matcher
accurate (5 cm, 0.01 rad).  Poses and conventions as in :mod:`.simulation`.  All
randomness comes from the ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from graph_slam_backend.eval.simulation import SimulatedGraph, noisy_graph, simulation_sigmas
from graph_slam_backend.geometry import se3
from graph_slam_backend.graph.pose_graph import EdgeKind

__all__ = ["LONG_LOOP_KINDS", "LongLoopConfig", "edge_noise", "revisit_pairs",
           "simulate_long_loops"]

LONG_LOOP_KINDS = {"corridor": 2, "outdoor": 2, "garage": 3}
"""The kinds and their dimension."""

_SPEEDS = {"corridor": 1.5, "outdoor": 2.0, "garage": 1.5}  # m/s
_DENSE = 0.05  # m between the points of a centreline before resampling


@dataclass
class LongLoopConfig:
    """Settings of :func:`simulate_long_loops`.

    Attributes
    ----------
    kind
        ``corridor``, ``outdoor`` or ``garage``.
    duration_s
        Length of the drive (s).
    node_period_s
        Time between consecutive poses (s).
    odometry_sigma
        ``(translation m, rotation rad)`` standard deviations of one odometry edge.
    closure_sigma
        The same for a loop closure.
    closure_radius
        A pose this close (m) to an earlier one ``min_gap_m`` of travel back gets a closure.
    min_gap_m
        Least travel (m) between the two poses of a closure.
    closure_every
        Only every this-many-th qualifying pose sends a closure (front-ends throttle).
    seed
        Seed of the random generator.
    """

    kind: str = "corridor"
    duration_s: float = 600.0
    node_period_s: float = 0.5
    odometry_sigma: tuple[float, float] = (0.02, 0.002)
    closure_sigma: tuple[float, float] = (0.05, 0.01)
    closure_radius: float = 1.2
    min_gap_m: float = 30.0
    closure_every: int = 2
    seed: int = 0


def _rounded_rectangle(a: float, b: float, r: float) -> np.ndarray:
    """Dense centreline ``(K, 2)`` of an ``a x b`` rectangle with corners of radius ``r``."""
    pieces = []
    corners = [(a / 2 - r, b / 2 - r, 0.0), (-a / 2 + r, b / 2 - r, np.pi / 2),
               (-a / 2 + r, -b / 2 + r, np.pi), (a / 2 - r, -b / 2 + r, 1.5 * np.pi)]
    for (cx, cy, start), (nx, ny, _) in zip(corners, corners[1:] + corners[:1], strict=True):
        phi = start + np.arange(0.0, np.pi / 2, _DENSE / r)
        pieces.append(np.column_stack([cx + r * np.cos(phi), cy + r * np.sin(phi)]))
        p0 = np.array([cx + r * np.cos(start + np.pi / 2), cy + r * np.sin(start + np.pi / 2)])
        p1 = np.array([nx + r * np.cos(start + np.pi / 2), ny + r * np.sin(start + np.pi / 2)])
        s = np.arange(0.0, np.linalg.norm(p1 - p0), _DENSE)[:, None] / max(
            np.linalg.norm(p1 - p0), 1e-9)
        pieces.append(p0 + s * (p1 - p0))
    return np.concatenate(pieces)


def _wavy_loop(radius: float = 50.0, amplitude: float = 0.15, waves: int = 3) -> np.ndarray:
    """Dense centreline of ``r(phi) = radius (1 + amplitude sin(waves phi))``."""
    phi = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    r = radius * (1 + amplitude * np.sin(waves * phi))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi)])


def _along(line: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, unit tangents and left normals of the closed ``line`` at arc lengths ``s``."""
    closed = np.vstack([line, line[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.mod(s, cum[-1])
    xy = np.column_stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])])
    ahead = np.column_stack([np.interp(np.mod(s + 0.25, cum[-1]), cum, closed[:, 0]),
                             np.interp(np.mod(s + 0.25, cum[-1]), cum, closed[:, 1])])
    behind = np.column_stack([np.interp(np.mod(s - 0.25, cum[-1]), cum, closed[:, 0]),
                              np.interp(np.mod(s - 0.25, cum[-1]), cum, closed[:, 1])])
    tangent = ahead - behind
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return xy, tangent, np.column_stack([-tangent[:, 1], tangent[:, 0]])


def _perimeter(line: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.vstack([line, line[:1]]), axis=0), axis=1).sum())


def _lateral(s: np.ndarray, perimeter: float, scatter: float,
             rng: np.random.Generator) -> np.ndarray:
    """Return a lateral offset (m) drawn per lap and blended along it (no jump between laps)."""
    laps = int(s.max() // perimeter) + 2
    offsets = rng.normal(0.0, scatter, laps)
    offsets[0] = 0.0
    return np.interp(s / perimeter, np.arange(laps), offsets)


def _planar_drive(line: np.ndarray, n: int, step: float, scatter: float, reverse_odd: bool,
                  rng: np.random.Generator) -> np.ndarray:
    """Laps of ``line``: ``(n, 3)`` poses with lateral scatter.

    With ``reverse_odd`` every other lap is driven the other way round, after turning on the
    spot (pi/4 per pose, 1.6 rad/s at a 0.5 s node period).
    """
    perimeter = _perimeter(line)
    s = np.arange(n) * step
    lap = (s // perimeter).astype(int)
    backwards = reverse_odd & (lap % 2 == 1)
    xy, tangent, normal = _along(line, np.where(backwards, -s, s))
    xy = xy + _lateral(s, perimeter, scatter, rng)[:, None] * normal
    tangent = np.where(backwards[:, None], -tangent, tangent)
    poses = np.column_stack([xy, np.arctan2(tangent[:, 1], tangent[:, 0])])
    if reverse_odd:  # turn on the spot before each new lap: hold the position, sweep
        pieces, begin = [], 0
        for k in (np.flatnonzero(np.diff(lap)) + 1).tolist():
            pieces.append(poses[begin:k])
            sweep = poses[k - 1, 2] + np.pi * np.arange(1, 4) / 4
            pieces.append(np.column_stack([np.repeat(poses[k - 1:k, :2], 3, 0), sweep]))
            begin = k
        poses = np.concatenate(pieces + [poses[begin:]])
    poses[:, 2] = np.angle(np.exp(1j * poses[:, 2]))
    return poses[:n]


def _garage_drive(n: int, step: float, rng: np.random.Generator) -> np.ndarray:
    """Laps of a three-floor car park, up and down again: ``(n, 7)`` poses."""
    line = _rounded_rectangle(40.0, 24.0, 3.0)
    perimeter, height, ramp_start, ramp_length = _perimeter(line), 3.0, 9.0, 18.0
    floors = np.array([0, 1, 2, 3, 2, 1])  # the floor each lap starts on, repeated
    s = np.arange(n) * step
    lap = (s // perimeter).astype(int)
    into = s - lap * perimeter  # arc length along this lap
    start = floors[lap % floors.size]
    end = floors[(lap + 1) % floors.size]
    climb = np.clip((into - ramp_start) / ramp_length, 0.0, 1.0)
    z = height * (start + (end - start) * climb)
    xy, tangent, normal = _along(line, s)
    xy = xy + _lateral(s, perimeter, 0.2, rng)[:, None] * normal
    on_ramp = (into > ramp_start) & (into < ramp_start + ramp_length)
    slope = np.where(on_ramp, height * (end - start) / ramp_length, 0.0)
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    pitch = -np.arctan(slope)
    zero = np.zeros(n)
    q = se3.quat_multiply(se3.from_rotation_vector(np.column_stack([zero, zero, yaw])),
                          se3.from_rotation_vector(np.column_stack([zero, pitch, zero])))
    return np.column_stack([xy, z, q])


def revisit_pairs(positions: np.ndarray, travel_m: np.ndarray, radius: float, min_gap_m: float,
                  every: int = 1) -> np.ndarray:
    """``(L, 2)`` pairs ``(older, newer)``: each newer pose's nearest earlier revisited one.

    A pose revisits an earlier one that lies within ``radius`` (m, KD-tree) and at least
    ``min_gap_m`` of travel before it (``travel_m``: the distance travelled at each pose,
    ``(N,)`` non-decreasing); of the poses that revisit, every ``every``-th (counted along
    the drive) keeps its pair, as a throttled front-end would.
    """
    tree = cKDTree(positions)
    near = tree.sparse_distance_matrix(tree, radius, output_type="coo_matrix")
    newer, older, dist = near.row, near.col, near.data
    keep = travel_m[newer] - travel_m[older] >= min_gap_m
    newer, older, dist = newer[keep], older[keep], dist[keep]
    order = np.lexsort((dist, newer))
    newer, older = newer[order], older[order]
    first = np.concatenate([[True], newer[1:] != newer[:-1]]) if newer.size else newer.astype(bool)
    newer, older = newer[first], older[first]
    keep = np.arange(newer.size) % max(int(every), 1) == 0
    return np.column_stack([older[keep], newer[keep]])


def edge_noise(dim: int, count: int, sigma: tuple[float, float],
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Tangent noise ``(count, d)`` and the information it was drawn from (g2o chart)."""
    s = simulation_sigmas(dim, *sigma)
    noise = rng.normal(size=(count, s.size)) * s
    chart = s.copy()
    if dim == 3:
        chart[3:] *= 0.5  # quaternion vector part: half the rotation vector
    return noise, np.broadcast_to(np.diag(chart**-2.0), (count, s.size, s.size)).copy()


def simulate_long_loops(config: LongLoopConfig | None = None) -> SimulatedGraph:
    """Simulate a long-loop stream; the graph's estimate is the composed noisy odometry.

    Returns
    -------
    SimulatedGraph
        The graph (odometry edges ``k -> k+1`` first, then the closures ``older -> newer``)
        and the ground truth ``(N, 3)`` or ``(N, 7)``.
    """
    cfg = config or LongLoopConfig()
    if cfg.kind not in LONG_LOOP_KINDS:
        raise ValueError(f"unknown long-loop kind {cfg.kind!r}: expected one of "
                         f"{', '.join(LONG_LOOP_KINDS)}")
    rng = np.random.default_rng(cfg.seed)
    dim = LONG_LOOP_KINDS[cfg.kind]
    n = max(int(round(cfg.duration_s / cfg.node_period_s)) + 1, 2)
    step = _SPEEDS[cfg.kind] * cfg.node_period_s
    if cfg.kind == "corridor":
        truth = _planar_drive(_rounded_rectangle(60.0, 10.0, 2.0), n, step, 0.3, True, rng)
    elif cfg.kind == "outdoor":
        truth = _planar_drive(_wavy_loop(), n, step, 0.4, False, rng)
    else:
        truth = _garage_drive(n, step, rng)
    pairs = revisit_pairs(truth[:, :dim], np.arange(n) * step, cfg.closure_radius, cfg.min_gap_m,
                          cfg.closure_every)
    odo_noise, odo_info = edge_noise(dim, n - 1, cfg.odometry_sigma, rng)
    loop_noise, loop_info = edge_noise(dim, pairs.shape[0], cfg.closure_sigma, rng)
    kind = np.concatenate([np.full(n - 1, EdgeKind.ODOMETRY),
                           np.full(pairs.shape[0], EdgeKind.LOOP_CLOSURE)]).astype(np.int8)
    return noisy_graph(truth, np.concatenate([np.arange(n - 1), pairs[:, 0]]),
                       np.concatenate([np.arange(1, n), pairs[:, 1]]), kind,
                       np.concatenate([odo_noise, loop_noise]),
                       np.concatenate([odo_info, loop_info]))
