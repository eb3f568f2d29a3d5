"""Large simulated drives for the scale bench: a 2D city walk and a 3D multi-level drive.

Both drive a grid of streets, intersections every ``street_spacing_m`` in a square block
whose side grows with the size (about ``sqrt(num_poses * area_per_pose_m2 / levels)``: 320 m
for a 100,000-pose walk), taking a random turn at every intersection (straight ahead with
``straight_probability``, else left or right alike).  Corners are quarter circles of
``corner_radius_m``; where the drive would leave the block it turns round in a turning bulb
(three arcs of ``turnaround_radius_m``: 60 degrees right, 300 left, 60 right) and comes back
along the street.  The drive keeps a lateral offset from the street's centre line, drawn at
every intersection passed (``lane_scatter_m``, kept through the turn, at most half its
radius) and in the middle of every street, linear in between, so a place is passed at a
different offset every time.  A keyframe every ``step_m`` of travel along that path (plan
view), at ``speed_m_s``: the heading turns by at most ``step_m`` over the tightest arc radius
per keyframe (1.5 to 2.5 rad/s with the defaults).

* ``city_walk`` (2D): poses ``(x, y, theta)``.
* ``multilevel_drive`` (3D): ``levels`` floors ``level_height_m`` apart, each the same grid,
  joined by scissor ramps (an up and a down ramp side by side, ``ramp_offset_m`` left of the
  centre line going up, right going down) on the street between the two middle columns of
  every ``ramp_rows_every``-th row; a pass over a ramp street goes one floor up or down at
  random (down from the top floor, up from the ground).  The climb is spread over the
  street's straight part; poses ``(x, y, z, qx, qy, qz, qw)`` facing along the motion
  (yaw from the heading, pitch from the slope, no roll).

Loop closures: from every pose to its nearest earlier pose within ``closure_radius_m`` (3D
distance in 3D, so floors never close to each other) and at least ``min_gap_m`` of travel
before it (:func:`graph_slam_backend.eval.long_loops.revisit_pairs`).  Odometry and
closure noise are drawn from the written information (:func:`~.long_loops.edge_noise`,
conventions of :mod:`.simulation`), so chi2 at the ground truth is chi-square with
``M * d`` degrees of freedom and at the optimum about ``(M - N) * d``.  Everything is
vectorised (no loop over poses) and all randomness comes from the ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph_slam_backend.eval.long_loops import edge_noise, revisit_pairs
from graph_slam_backend.eval.simulation import add_wrong_closures, noisy_graph
from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.pose_graph import EdgeKind, PoseGraph

__all__ = ["SCALE_DRIVE_KINDS", "ScaleDrive", "ScaleDriveConfig", "simulate_scale_drive"]

SCALE_DRIVE_KINDS = {"city_walk": 2, "multilevel_drive": 3}
"""The kinds and their dimension."""

_UNIT = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # east, north, west, south
_SQRT3 = np.sqrt(3.0)
#: Default street spacing (m): city blocks; longer streets where ramps climb a floor.
_STREET_SPACING = {"city_walk": 16.0, "multilevel_drive": 30.0}


@dataclass
class ScaleDriveConfig:
    """Settings of :func:`simulate_scale_drive` (lengths in m, angles in rad).

    Attributes
    ----------
    kind
        ``city_walk`` (2D) or ``multilevel_drive`` (3D).
    num_poses
        Keyframes of the drive (at least 2).
    seed
        Seed of the random generator.
    step_m, speed_m_s
        Travel between keyframes along the driven path (plan view), and the speed (node
        period ``step_m / speed_m_s``).
    street_spacing_m
        Distance between neighbouring intersections; ``None``: 16 for the city walk, 30
        for the multi-level drive (a ramp street climbs a floor at about 14 %).
    corner_radius_m, turnaround_radius_m
        Radius of the corners, and of the turning bulb's arcs.
    lane_scatter_m
        Standard deviation of the lateral offset drawn at every intersection and street
        middle passed.
    straight_probability
        Chance of going straight ahead at an intersection (not at the edge).
    area_per_pose_m2
        Block area per keyframe and floor: it sets the side of the block.
    levels, level_height_m, ramp_rows_every, ramp_offset_m
        3D only: floors, their spacing, which rows have a ramp, the ramps' lateral offset.
    closure_radius_m, min_gap_m
        A pose closes to its nearest earlier pose this near and this much travel back.
    odometry_sigma, closure_sigma
        ``(translation m, rotation rad)`` standard deviations of one edge (both the
        defaults of :class:`~.simulation.SimulationConfig`: 0.57 degrees of heading noise
        per 1 m step: dead reckoning is metres off within a few hundred steps).
    wrong_fraction
        Wrong closures added, as a fraction of the true ones
        (:func:`~.simulation.add_wrong_closures`, never on a linked pair); 0 for none.
    """

    kind: str = "city_walk"
    num_poses: int = 10_000
    seed: int = 0
    step_m: float = 1.0
    speed_m_s: float = 1.5
    street_spacing_m: float | None = None
    corner_radius_m: float = 4.0
    turnaround_radius_m: float = 2.0
    lane_scatter_m: float = 1.5
    straight_probability: float = 0.5
    area_per_pose_m2: float = 1.0
    levels: int = 4
    level_height_m: float = 3.0
    ramp_rows_every: int = 3
    ramp_offset_m: float = 2.0
    closure_radius_m: float = 0.5
    min_gap_m: float = 30.0
    odometry_sigma: tuple[float, float] = (0.05, 0.01)
    closure_sigma: tuple[float, float] = (0.05, 0.01)
    wrong_fraction: float = 0.0

    def __post_init__(self) -> None:
        """Refuse settings the geometry cannot drive.

        Raises
        ------
        ValueError
            For an unknown kind, fewer than 2 poses, a non-positive step, speed, radius or
            area, streets too short for their corners (less than two steps of straight
            street beside a corner and a turning bulb), or a 3D drive with fewer than 2
            levels.
        """
        if self.kind not in SCALE_DRIVE_KINDS:
            raise ValueError(f"unknown scale drive {self.kind!r}: expected one of "
                             f"{', '.join(SCALE_DRIVE_KINDS)}")
        if self.street_spacing_m is None:
            self.street_spacing_m = _STREET_SPACING[self.kind]
        if self.num_poses < 2:
            raise ValueError(f"num_poses must be >= 2, got {self.num_poses}")
        for name in ("step_m", "speed_m_s", "corner_radius_m", "area_per_pose_m2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.turnaround_radius_m > 0 or _shortest_line(self) < 2.0 * self.step_m:
            raise ValueError(f"street_spacing_m {self.street_spacing_m} leaves less than two "
                             f"steps of straight street beside a corner (corner_radius_m "
                             f"{self.corner_radius_m}) and a turning bulb (turnaround_radius_m "
                             f"{self.turnaround_radius_m})")
        if self.kind == "multilevel_drive" and self.levels < 2:
            raise ValueError(f"a multi-level drive needs levels >= 2, got {self.levels}")

    @property
    def dim(self) -> int:
        """2 or 3."""
        return SCALE_DRIVE_KINDS[self.kind]

    @property
    def node_period_s(self) -> float:
        """Time between keyframes (s)."""
        return self.step_m / self.speed_m_s


@dataclass
class ScaleDrive:
    """A simulated drive.

    Attributes
    ----------
    graph
        Odometry ``k -> k+1`` first, then the closures ``older -> newer`` (true ones first,
        then any wrong ones); the estimate is the composed noisy odometry.
    ground_truth
        ``(N, 3)`` or ``(N, 7)``.
    true_closures
        ``(M,)`` bool: the edges that are true loop closures.
    travel_m
        ``(N,)``: distance travelled (plan view) at each keyframe.
    node_period_s
        Time between keyframes.
    block_side_m
        Side of the square block of streets.
    """

    graph: PoseGraph
    ground_truth: np.ndarray
    true_closures: np.ndarray
    travel_m: np.ndarray
    node_period_s: float
    block_side_m: float


# ------------------------------------------------------------------------ the street grid
def _shortest_line(cfg: ScaleDriveConfig) -> float:
    """Return the shortest straight part of a street (a corner or bulb at either end)."""
    bulb = (1.0 + _SQRT3) * cfg.turnaround_radius_m
    return cfg.street_spacing_m - max(2.0 * cfg.corner_radius_m, cfg.corner_radius_m + bulb)


def _reflect(u: np.ndarray, top: int) -> np.ndarray:
    """Fold integers onto ``0..top`` by reflection at both ends (period ``2 top``)."""
    m = np.mod(u, 2 * top)
    return np.where(m > top, 2 * top - m, m)


def _intersections(count: int, nodes: int, cfg: ScaleDriveConfig,
                   rng: np.random.Generator) -> np.ndarray:
    """``(count + 1, 2)`` int grid indices of the intersections passed, in order.

    A random walk of turns on the unbounded grid, folded into ``nodes x nodes`` by
    reflection: where the walk would leave the block the drive comes back (a U-turn).
    """
    side = (1.0 - cfg.straight_probability) / 2.0
    turns = rng.choice([-1, 0, 1], size=count, p=[side, cfg.straight_probability, side])
    heading = (rng.integers(4) + np.cumsum(turns)) % 4
    walk = np.concatenate([np.zeros((1, 2), int), np.cumsum(_UNIT[heading], axis=0)])
    return _reflect(walk + nodes // 2, nodes - 1)


def _floors(directions: np.ndarray, nodes_at: np.ndarray, nodes: int, cfg: ScaleDriveConfig,
            rng: np.random.Generator) -> np.ndarray:
    """``(S + 1,)`` floor at each intersection passed (3D; all 0 in 2D).

    A pass over a ramp street (east-west, between the two middle columns, on every
    ``ramp_rows_every``-th row) goes one floor up or down at random, folded into the floors.
    """
    if cfg.dim == 2:
        return np.zeros(nodes_at.shape[0], int)
    column = np.minimum(nodes_at[:-1, 0], nodes_at[1:, 0])
    ramp = ((directions[:, 1] == 0) & (column == (nodes - 2) // 2)
            & (nodes_at[:-1, 1] % cfg.ramp_rows_every == 1))
    change = np.where(ramp, rng.choice([-1, 1], size=ramp.size), 0)
    return _reflect(np.concatenate([[0], np.cumsum(change)]), cfg.levels - 1)


@dataclass
class _Turns:
    """How the drive turns at each intersection passed (inner ones: ``1..S-1``)."""

    d: np.ndarray  # (S, 2) unit grid steps of the streets
    corner: np.ndarray  # (S - 1,) a left or right turn
    uturn: np.ndarray  # (S - 1,) a turning bulb at the edge of the block
    cross: np.ndarray  # (S - 1,) +1 left, -1 right, 0 otherwise


def _turns(nodes_at: np.ndarray) -> _Turns:
    """Return how the drive turns at the intersections ``nodes_at`` (grid indices)."""
    d = np.diff(nodes_at, axis=0)
    dot = np.einsum("ij,ij->i", d[:-1], d[1:])
    cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    return _Turns(d, dot == 0, dot == -1, cross)


def _lanes(turns: _Turns, floors: np.ndarray, cfg: ScaleDriveConfig,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Return the lateral offsets, left of the centre line, at the intersections and streets.

    ``(S + 1,)`` at the intersections passed, ``(S,)`` at the middle of the streets.
    At an intersection drawn with ``lane_scatter_m`` and clipped to half the radius of the
    arcs there (kept through the turn); at a street's middle the mean of its two ends plus
    half that scatter, and on a ramp street ``ramp_offset_m`` to the left going up, to the
    right going down (scissor ramps).
    """
    s_count = turns.d.shape[0]
    at_node = rng.normal(0.0, cfg.lane_scatter_m, s_count + 1)
    limit = np.full(s_count + 1, 0.5 * cfg.corner_radius_m)
    limit[1:-1][turns.uturn] = 0.5 * cfg.turnaround_radius_m
    at_node = np.clip(at_node, -limit, limit)
    middle = (0.5 * (at_node[:-1] + at_node[1:]) + rng.normal(0.0, 0.5 * cfg.lane_scatter_m,
                                                               s_count)
              + cfg.ramp_offset_m * np.diff(floors))
    return at_node, middle


@dataclass
class _Pieces:
    """The path as pieces, five per street passed (unused ones have length 0).

    Per street: the straight part's two halves (lines), then up to three arcs at its end
    intersection.  A line starts at ``origin`` with heading ``angle``; an arc (``sweep`` +1
    to the left, -1 to the right) has its centre at ``origin`` and starts at polar angle
    ``angle``.  ``lateral_*`` is the offset (left of the centre line) at the piece's ends,
    constant along an arc; ``travel`` is the piece's length on the offset path (plan view),
    ``travel_start`` the cumulative travel at its start.
    """

    length: np.ndarray
    origin: np.ndarray
    angle: np.ndarray
    sweep: np.ndarray
    radius: np.ndarray
    lateral_start: np.ndarray
    lateral_end: np.ndarray
    travel: np.ndarray
    travel_start: np.ndarray


def _pieces(nodes_at: np.ndarray, turns: _Turns, at_node: np.ndarray, middle: np.ndarray,
            cfg: ScaleDriveConfig) -> _Pieces:
    """Return the pieces of the drive through the intersections ``nodes_at`` (grid indices).

    A corner is a quarter circle of ``corner_radius_m``; a turning bulb is three arcs of
    ``turnaround_radius_m`` (60 degrees right, 300 left, 60 right) that end on the street it
    came along, heading back.
    """
    spacing, r, rb = cfg.street_spacing_m, cfg.corner_radius_m, cfg.turnaround_radius_m
    d, corner, uturn = turns.d, turns.corner, turns.uturn
    s_count = d.shape[0]
    d_in, d_out = d[:-1], d[1:]
    cut = np.zeros(s_count + 1)
    cut[1:-1] = np.where(corner, r, np.where(uturn, (1.0 + _SQRT3) * rb, 0.0))
    half = 0.5 * (spacing - cut[:-1] - cut[1:])
    node_xy = nodes_at * spacing
    heading_in = np.arctan2(d_in[:, 1], d_in[:, 0])
    left_in = np.column_stack([-d_in[:, 1], d_in[:, 0]])
    bulb = node_xy[1:-1] - (1.0 + _SQRT3) * rb * d_in  # where the turning bulb begins
    shape = (s_count, 5)
    length, angle, sweep, radius = (np.zeros(shape), np.zeros(shape), np.zeros(shape),
                                    np.ones(shape))
    origin = np.zeros(shape + (2,))
    length[:, :2] = half[:, None]
    origin[:, 0] = node_xy[:-1] + cut[:-1, None] * d
    origin[:, 1] = origin[:, 0] + half[:, None] * d
    angle[:, :2] = np.arctan2(d[:, 1], d[:, 0])[:, None]
    # the arcs at the end of streets 0..S-2
    length[:-1, 2] = np.where(corner, 0.5 * np.pi * r, np.where(uturn, np.pi * rb / 3.0, 0.0))
    length[:-1, 3] = np.where(uturn, 5.0 * np.pi * rb / 3.0, 0.0)
    length[:-1, 4] = np.where(uturn, np.pi * rb / 3.0, 0.0)
    radius[:-1, 2] = np.where(corner, r, rb)
    radius[:-1, 3:] = rb
    origin[:-1, 2] = np.where(corner[:, None], node_xy[1:-1] + r * (d_out - d_in),
                              bulb - rb * left_in)
    origin[:-1, 3] = bulb + _SQRT3 * rb * d_in
    origin[:-1, 4] = bulb + rb * left_in
    angle[:-1, 2] = np.where(corner, np.arctan2(-d_out[:, 1], -d_out[:, 0]),
                             heading_in + 0.5 * np.pi)
    angle[:-1, 3] = heading_in + 7.0 * np.pi / 6.0
    angle[:-1, 4] = heading_in - np.pi / 6.0
    sweep[:-1, 2] = np.where(corner, turns.cross, np.where(uturn, -1.0, 0.0))
    sweep[:-1, 3] = np.where(uturn, 1.0, 0.0)
    sweep[:-1, 4] = np.where(uturn, -1.0, 0.0)
    end = at_node[1:, None]
    lat0 = np.column_stack([at_node[:-1], middle, np.repeat(end, 3, axis=1)])
    lat1 = np.column_stack([middle, np.repeat(end, 4, axis=1)])
    travel = np.where(sweep != 0, length * (1.0 - sweep * lat0 / radius),
                      np.hypot(length, lat1 - lat0))
    travel_start = np.concatenate([[0.0], np.cumsum(travel.ravel())[:-1]])
    return _Pieces(length.ravel(), origin.reshape(-1, 2), angle.ravel(), sweep.ravel(),
                   radius.ravel(), lat0.ravel(), lat1.ravel(), travel.ravel(), travel_start)


def _plan_view(p: _Pieces, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(K, 2)`` and headings ``(K,)`` of the drive at travels ``tau`` (plan view)."""
    k = np.searchsorted(p.travel_start, tau, side="right") - 1  # skips zero-length pieces
    f = (tau - p.travel_start[k]) / p.travel[k]
    u, sweep, angle, origin = f * p.length[k], p.sweep[k], p.angle[k], p.origin[k]
    lateral = p.lateral_start[k] + f * (p.lateral_end[k] - p.lateral_start[k])
    polar = angle + sweep * u / p.radius[k]
    on_arc = sweep != 0
    centre = np.where(on_arc[:, None],
                      origin + p.radius[k, None] * np.column_stack([np.cos(polar),
                                                                     np.sin(polar)]),
                      origin + u[:, None] * np.column_stack([np.cos(angle), np.sin(angle)]))
    tangent = np.where(on_arc, polar + 0.5 * np.pi * sweep, angle)
    xy = centre + lateral[:, None] * np.column_stack([-np.sin(tangent), np.cos(tangent)])
    drift = np.arctan2(p.lateral_end[k] - p.lateral_start[k], p.length[k])  # 0 on arcs
    return xy, se2.wrap_angle(tangent + np.where(on_arc, 0.0, drift))


def _profile(knots_s: np.ndarray, knots_v: np.ndarray, s: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-linear ``v(s)`` through the knots (sorted) and its slope ``dv/ds``."""
    value = np.interp(s, knots_s, knots_v)
    width = np.diff(knots_s)
    slopes = np.divide(np.diff(knots_v), width, out=np.zeros_like(width), where=width > 0)
    k = np.clip(np.searchsorted(knots_s, s, side="right") - 1, 0, slopes.size - 1)
    return value, slopes[k]


def _ground_truth(cfg: ScaleDriveConfig, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """Return the drive ``(N, 3 | 7)``, the travel at each pose ``(N,)``, the block's side."""
    n, spacing = cfg.num_poses, cfg.street_spacing_m
    levels = cfg.levels if cfg.dim == 3 else 1
    nodes = max(4, int(np.ceil(np.sqrt(n * cfg.area_per_pose_m2 / levels) / spacing)) + 1)
    travel = np.arange(n) * cfg.step_m
    # a street takes at least its shortest straight part of travel
    streets = int(np.ceil(1.2 * travel[-1] / _shortest_line(cfg))) + 4
    nodes_at = _intersections(streets, nodes, cfg, rng)
    turns = _turns(nodes_at)
    floors = _floors(turns.d, nodes_at, nodes, cfg, rng)
    pieces = _pieces(nodes_at, turns, *_lanes(turns, floors, cfg, rng), cfg)
    if pieces.travel_start[-1] + pieces.travel[-1] < travel[-1]:
        raise RuntimeError("scale drive: too few streets drawn for the travel")  # not reached
    xy, yaw = _plan_view(pieces, travel)
    side = (nodes - 1) * spacing
    if cfg.dim == 2:
        return np.column_stack([xy, yaw]), travel, side
    # the climb of a ramp street spreads over its straight part (two halves), floors flat
    line_start = pieces.travel_start.reshape(-1, 5)[:, 0]
    line_end = line_start + pieces.travel.reshape(-1, 5)[:, :2].sum(1)
    z, slope = _profile(np.column_stack([line_start, line_end]).ravel(),
                        cfg.level_height_m * np.column_stack([floors[:-1], floors[1:]])
                        .ravel().astype(float), travel)
    zero = np.zeros(n)
    q = se3.quat_multiply(se3.from_rotation_vector(np.column_stack([zero, zero, yaw])),
                          se3.from_rotation_vector(np.column_stack([zero, -np.arctan(slope),
                                                                    zero])))
    return np.column_stack([xy, z, q]), travel, side


def simulate_scale_drive(config: ScaleDriveConfig | None = None) -> ScaleDrive:
    """Simulate a city walk or a multi-level drive (see the module docstring).

    Returns
    -------
    ScaleDrive
        The graph (estimate: dead reckoning from the true first pose), the ground truth,
        which edges are true closures, the travel per pose, the node period and the side
        of the block.
    """
    cfg = config or ScaleDriveConfig()
    rng = np.random.default_rng(cfg.seed)
    dim, n = cfg.dim, cfg.num_poses
    truth, travel, side = _ground_truth(cfg, rng)
    pairs = revisit_pairs(truth[:, :dim], travel, cfg.closure_radius_m, cfg.min_gap_m)
    odo_noise, odo_info = edge_noise(dim, n - 1, cfg.odometry_sigma, rng)
    loop_noise, loop_info = edge_noise(dim, pairs.shape[0], cfg.closure_sigma, rng)
    kind = np.concatenate([np.full(n - 1, EdgeKind.ODOMETRY),
                           np.full(pairs.shape[0], EdgeKind.LOOP_CLOSURE)]).astype(np.int8)
    sim = noisy_graph(truth, np.concatenate([np.arange(n - 1), pairs[:, 0]]),
                      np.concatenate([np.arange(1, n), pairs[:, 1]]), kind,
                      np.concatenate([odo_noise, loop_noise]),
                      np.concatenate([odo_info, loop_info]))
    graph, true_closures = sim.graph, kind == EdgeKind.LOOP_CLOSURE
    if cfg.wrong_fraction > 0 and pairs.shape[0]:
        graph, wrong = add_wrong_closures(graph, cfg.wrong_fraction, seed=cfg.seed,
                                          avoid_linked=True)
        true_closures = (graph.edge_kind == EdgeKind.LOOP_CLOSURE) & ~wrong
    return ScaleDrive(graph, truth, true_closures, travel, cfg.node_period_s, side)
