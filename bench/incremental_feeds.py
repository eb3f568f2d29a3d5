"""The two streamed solvers of ``bench_incremental.py``: our Backend and GTSAM iSAM2.

A g2o file (2D or 3D, vertex ids ``0..N-1``) is cut into what arrives with each vertex
(:func:`load_stream`), turned into front-end messages (:func:`build_messages`), and fed,
tick by tick, to :class:`OursFeed` (a :class:`~graph_slam_backend.backend.facade.Backend`) and
to :class:`Isam2Feed` (``gtsam.ISAM2``).  Benchmark harness only: nothing in the package or
the tests imports it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graph_slam_backend.backend import Backend, OptimizationSnapshot, run_optimization
from graph_slam_backend.bags.simulated.bag_form import edge_covariances
from graph_slam_backend.geometry import group, pose_to_pose7, se2, se3
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.io.g2o import read_g2o
from graph_slam_backend.noise.information import embed_2d
from graph_slam_backend.noise.propagation import body_to_parent_covariance
from graph_slam_backend.params.config import BackendConfig

STAMP_STEP_NS = 100_000_000  # 0.1 s between vertices
STAMP_BASE_NS = 1_000_000_000  # vertex 0 at 1 s: the back-end rejects stamp 0 (unset)
PRIOR_SIGMA = 1e-6  # iSAM2 prior on pose 0 (isotropic), as bench_datasets.py / peers.py
#: ROS tangent (t, rotation vector) -> GTSAM's tangent order (2D: x, y, theta; 3D: rot, t).
GTSAM_TANGENT_ORDER = {2: np.arange(3), 3: np.array([3, 4, 5, 0, 1, 2])}


def _symmetric(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + np.swapaxes(m, -1, -2))


# ------------------------------------------------------------------------------ data
@dataclass
class Stream:
    """The file cut into what arrives with each vertex.

    Attributes
    ----------
    path
        The ``.g2o`` file.
    graph
        The file's graph restricted to the first ``num_poses`` vertices (edges among them).
    odom_edge
        ``(N - 1,)``: the edge ``k -> k + 1`` of vertex ``k + 1`` (the first in the file).
    loop_edge
        Every other edge (file order).
    loops_at
        For each vertex, the indices into ``loop_edge`` whose newer vertex it is.
    """

    path: Path
    graph: PoseGraph
    odom_edge: np.ndarray
    loop_edge: np.ndarray
    loops_at: list[list[int]]

    @property
    def dim(self) -> int:
        """2 or 3."""
        return self.graph.dim

    @property
    def num_poses(self) -> int:
        """Vertices streamed."""
        return self.graph.num_poses

    @property
    def num_messages(self) -> int:
        """Odometry messages plus loop closures."""
        return self.num_poses + int(self.loop_edge.size)

    @property
    def edge_newer(self) -> np.ndarray:
        """``(M,)``: the newer vertex of every edge (it arrives with that vertex)."""
        return np.maximum(self.graph.edge_i, self.graph.edge_j)


def load_stream(path: Path, max_poses: int | None) -> Stream:
    """Read a g2o file and split its edges into odometry and loop closures.

    The odometry edge of vertex ``k`` is the first edge ``k-1 -> k`` in the file; every
    other edge (including any further edge between consecutive vertices) is a loop closure.

    Parameters
    ----------
    path
        The ``.g2o`` file (2D or 3D, vertex ids ``0..N-1``).
    max_poses
        Stream only the first this many vertices (and the edges among them).

    Returns
    -------
    Stream
    """
    full = read_g2o(path)
    if not np.array_equal(full.vertex_ids, np.arange(full.num_poses)):
        raise SystemExit(f"{path}: vertex ids must be 0..N-1 in order")
    n = full.num_poses if max_poses is None else min(max_poses, full.num_poses)
    graph = prefix_graph(full, n, full.poses[:n])
    ei, ej = graph.edge_i, graph.edge_j
    odom_edge = np.full(n, -1, dtype=np.int64)
    for e in np.flatnonzero(ej == ei + 1)[::-1]:  # reversed: the first one in the file wins
        odom_edge[ej[e]] = e
    if (odom_edge[1:] < 0).any():
        missing = int(np.flatnonzero(odom_edge[1:] < 0)[0]) + 1
        raise SystemExit(f"{path}: no odometry edge {missing - 1} -> {missing}")
    is_odom = np.zeros(graph.num_edges, dtype=bool)
    is_odom[odom_edge[1:]] = True
    loops = np.flatnonzero(~is_odom)
    loops_at: list[list[int]] = [[] for _ in range(n)]
    for k, v in enumerate(np.maximum(ei[loops], ej[loops]).tolist()):
        loops_at[v].append(k)
    return Stream(path=path, graph=graph, odom_edge=odom_edge[1:], loop_edge=loops,
                  loops_at=loops_at)


def prefix_graph(graph: PoseGraph, k: int, poses: np.ndarray) -> PoseGraph:
    """The first ``k`` vertices of ``graph`` at ``poses`` (``(k, p)``) and the edges among them."""
    keep = np.flatnonzero(np.maximum(graph.edge_i, graph.edge_j) < k)
    out = PoseGraph(graph.dim)
    out.add_poses(np.asarray(poses[:k], dtype=float))
    out.add_edges(graph.edge_i[keep], graph.edge_j[keep], graph.measurements[keep],
                  graph.information[keep], graph.edge_kind[keep], check_definite=False)
    return out


@dataclass
class Messages:
    """Front-end messages, built before anything is timed.

    Attributes
    ----------
    stamps
        ``(N,)`` int nanoseconds.
    odom_pose7, odom_cov6
        Odometry message ``k``: ROS pose ``(N, 7)`` and covariance ``(N, 6, 6)``.
    closures
        Per vertex: ``(stamp_i, stamp_j, rel_pose7, cov6)`` of the closures sent after it.
    """

    stamps: list[int]
    odom_pose7: np.ndarray
    odom_cov6: np.ndarray
    closures: list[list[tuple[int, int, np.ndarray, np.ndarray]]]


def _ros6(cov: np.ndarray, dim: int) -> np.ndarray:
    """ROS 6x6 of tangent covariances (2D: rows/cols (0, 1, 5); 3D: already 6x6)."""
    return embed_2d(cov) if dim == 2 else cov


def build_messages(stream: Stream) -> Messages:
    """What a front-end would publish for the stream (2D or 3D).

    * Odometry pose ``O_k = O_{k-1} * z_{k-1,k}``, ``O_0`` = identity; its covariance
      (mode ``delta``: the motion since the previous message, body frame) is the edge's
      ROS-ordered body covariance
      (:func:`graph_slam_backend.bags.simulated.bag_form.edge_covariances`:
      2D ``inv(Omega)``, 3D g2o's (t, quaternion vector) information turned into a
      (t, rotation vector) covariance); message 0, which has no previous motion, carries
      the covariance of edge ``0 -> 1``.
    * Loop closure ``(i, j, z, C)`` with ``i < j``: stamps ``(t_i, t_j)``, relative pose
      ``z``.  ``C`` is in the frame of ``z`` (right perturbation); a ROS pose covariance is
      along the axes of the parent (robot at ``t_i``), so the message carries
      ``body_to_parent_covariance(C, z)``; the back-end rotates it back.  An edge with
      ``i > j`` is sent inverted: ``inv(z)`` with body covariance ``Ad(z) C Ad(z)^T``
      (first order).
    """
    n, dim, g = stream.num_poses, stream.dim, group(stream.dim)
    graph = stream.graph
    stamps = [STAMP_BASE_NS + k * STAMP_STEP_NS for k in range(n)]
    cov = edge_covariances(graph)
    odom = np.repeat(g.identity()[None], n, axis=0)
    odom_meas = graph.measurements[stream.odom_edge]
    for k in range(1, n):
        odom[k] = g.compose(odom[k - 1], odom_meas[k - 1])
    odom_cov = cov[stream.odom_edge] if n > 1 else np.eye(g.TANGENT_SIZE)[None] * 1e-4
    odom_cov6 = _ros6(np.concatenate([odom_cov[:1], odom_cov], axis=0)[:n], dim)
    closures: list[list[tuple[int, int, np.ndarray, np.ndarray]]] = [[] for _ in range(n)]
    for v in range(n):
        for k in stream.loops_at[v]:
            e = int(stream.loop_edge[k])
            i, j = int(graph.edge_i[e]), int(graph.edge_j[e])
            z, c_body = graph.measurements[e], cov[e]
            if i > j:
                ad = g.adjoint(z)
                c_body, z, i, j = ad @ c_body @ ad.T, g.inverse(z), j, i
            c_parent = _symmetric(body_to_parent_covariance(c_body, z, dim))
            closures[v].append((stamps[i], stamps[j], pose_to_pose7(z, dim), _ros6(c_parent, dim)))
    return Messages(stamps, pose_to_pose7(odom, dim), odom_cov6, closures)


def tick_boundaries(num_poses: int, every: int) -> list[int]:
    """Keyframe counts after which a tick runs: every ``every`` and at the end."""
    return sorted(set(range(every, num_poses + 1, every)) | {num_poses})


# ------------------------------------------------------------------------------ ours
@dataclass
class OursTick:
    """One back-end optimization tick (prepare + run + apply)."""

    keyframes: int
    edges: int
    wall_ms: float
    cpu_ms: float
    prepare_ms: float
    solve_ms: float
    apply_ms: float
    iterations: int
    status: str
    accepted: bool
    chi2_initial: float
    chi2_final: float
    linear_solver: str


def parse_override(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` for a :class:`BackendConfig` field, VALUE parsed by the field's type.

    Types: ``float`` (``inf`` allowed), ``int``, ``bool`` (``true`` / ``false``), ``str``,
    ``list[float]`` (comma-separated, brackets optional).

    Raises
    ------
    ValueError
        For an unknown field or a value that does not parse.
    """
    name, sep, value = text.partition("=")
    name, value = name.strip(), value.strip()
    fields = {f.name: f for f in dataclasses.fields(BackendConfig)}
    if not sep or name not in fields:
        raise ValueError(f"--set {text!r}: expected NAME=VALUE with NAME a BackendConfig field")
    kind = fields[name].type if isinstance(fields[name].type, str) else fields[name].type.__name__
    if kind == "bool":
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"--set {name}: expected true or false, got {value!r}")
        return name, value.lower() in ("true", "1")
    if kind == "int":
        return name, int(value)
    if kind == "float":
        return name, float(value)
    if kind.startswith("list"):
        return name, [float(v) for v in value.strip("[]").split(",") if v.strip()]
    return name, value


def override_argument(text: str) -> tuple[str, object]:
    """:func:`parse_override` as an argparse ``type`` (``--set``): errors as usage errors."""
    try:
        return parse_override(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def backend_config(dim: int, overrides: dict[str, object]) -> tuple[BackendConfig, dict]:
    """The bench's back-end configuration and the fields it set (for the report).

    Every message is a keyframe (thresholds 0, no time criterion), ``delta`` odometry
    covariance, unbounded odometry history, no speed / step limits (the stamps are
    synthetic), every ``*kernel`` field that accepts ``'none'`` set to ``'none'`` (robust
    kernels off); ``overrides`` (``--set``) on top.  Everything else is the default.
    """
    kernels = {f.name: "none" for f in dataclasses.fields(BackendConfig)
               if "kernel" in f.name and "none" in (f.metadata.get("choices") or ())}
    settings: dict[str, object] = dict(
        mode=f"{dim}d", keyframe_distance=0.0, keyframe_angle=0.0, keyframe_time=0.0,
        odometry_covariance="delta", odometry_history_seconds=math.inf,
        max_linear_speed=math.inf, max_angular_speed=math.inf,
        max_step_mahalanobis=math.inf, **kernels)
    settings.update(overrides)
    return BackendConfig(**settings), settings


class OursFeed:
    """Our back-end, fed message by message and optimized on :meth:`tick`."""

    def __init__(self, stream: Stream, msgs: Messages, overrides: dict[str, object]) -> None:
        self.config, self.settings = backend_config(stream.dim, overrides)
        self.backend = Backend(self.config)
        self.msgs = msgs
        self.fed = 0
        self.feed_wall_s = self.feed_cpu_s = 0.0
        self.closures_accepted = self.closures_rejected = 0
        self.last_snapshot: OptimizationSnapshot | None = None

    def feed(self, upto: int) -> None:
        """Send the odometry (and closures) of the vertices up to ``upto`` (exclusive)."""
        backend, msgs = self.backend, self.msgs
        w0, c0 = time.perf_counter(), time.process_time()
        for k in range(self.fed, upto):
            backend.add_odometry(msgs.stamps[k], msgs.odom_pose7[k], msgs.odom_cov6[k])
            for ti, tj, z7, c6 in msgs.closures[k]:
                if backend.add_loop_closure(ti, tj, z7, c6).accepted:
                    self.closures_accepted += 1
                else:
                    self.closures_rejected += 1
        self.feed_wall_s += time.perf_counter() - w0
        self.feed_cpu_s += time.process_time() - c0
        self.fed = upto

    def tick(self, full: bool = False) -> OursTick:
        """Time ``prepare_optimization(full)`` + ``run_optimization`` + apply.

        ``full=False`` is the timer's tick: the per-tick limits ``tick_max_iterations`` /
        ``optimization_time_budget`` apply when set (``--set``).
        """
        backend = self.backend
        w0, c0 = time.perf_counter(), time.process_time()
        snapshot = backend.prepare_optimization(full)
        w1 = time.perf_counter()
        result = run_optimization(snapshot)
        w2 = time.perf_counter()
        summary = backend.apply_optimization(snapshot, result)
        w3, c3 = time.perf_counter(), time.process_time()
        self.last_snapshot = snapshot
        return OursTick(
            keyframes=summary.keyframes, edges=summary.edges,
            wall_ms=1e3 * (w3 - w0), cpu_ms=1e3 * (c3 - c0),
            prepare_ms=1e3 * (w1 - w0), solve_ms=1e3 * (w2 - w1), apply_ms=1e3 * (w3 - w2),
            iterations=summary.iterations, status=str(summary.status),
            accepted=bool(summary.accepted),
            chi2_initial=summary.chi2_initial, chi2_final=summary.chi2_final,
            linear_solver=getattr(result, "linear_solver", ""))

    def refine(self) -> tuple[OursTick, str]:
        """The refinement after the stream, timed as a tick; returns it and how it ran.

        A full run (no per-tick limits) of the unchanged graph, as the node makes on
        ``~/optimize`` or when a timer tick finds nothing new after a tick that stopped
        short of convergence.
        """
        how = ("full run after a tick short of convergence" if self.backend.needs_optimization
               else "full run of the converged estimate")
        return self.tick(full=True), how

    def poses(self) -> np.ndarray:
        """The keyframe poses (a copy)."""
        return np.array(self.backend.keyframe_poses(), dtype=float)


# ------------------------------------------------------------------------------ iSAM2
@dataclass
class IsamTick:
    """One iSAM2 tick: ``update`` with the new poses and factors, then ``calculateEstimate``."""

    keyframes: int
    factors: int
    wall_ms: float
    cpu_ms: float
    update_ms: float
    estimate_ms: float


def gtsam_pose(pose: np.ndarray, dim: int):  # noqa: ANN201 - gtsam type
    """A ``gtsam.Pose2`` / ``gtsam.Pose3`` of one of our poses."""
    import gtsam

    if dim == 2:
        return gtsam.Pose2(*pose.tolist())
    x, y, z, qx, qy, qz, qw = pose.tolist()
    return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), gtsam.Point3(x, y, z))


def gtsam_factors(graph: PoseGraph) -> list:
    """``BetweenFactorPose2/3`` of every edge, with our cost's information.

    The information is that of the ROS-ordered body covariance (3D: g2o's (t, quaternion
    vector) information turned into (t, rotation vector), i.e. rotation weights / 4),
    reordered to GTSAM's tangent (3D: rotation first).  To first order in the error,
    GTSAM's ``Logmap(z^-1 X_i^-1 X_j)`` then has the same cost as our (g2o's) error.
    ``gtsam.readG2o`` does not do this: it keeps the file's information unchanged (only
    reordered), so its 3D factors weight rotation errors 4x (see bench/README.md).
    """
    import gtsam

    dim = graph.dim
    order = GTSAM_TANGENT_ORDER[dim]
    info = _symmetric(np.linalg.inv(edge_covariances(graph)))[:, order][:, :, order]
    between = gtsam.BetweenFactorPose2 if dim == 2 else gtsam.BetweenFactorPose3
    return [between(int(i), int(j), gtsam_pose(z, dim), gtsam.noiseModel.Gaussian.Information(m))
            for i, j, z, m in zip(graph.edge_i, graph.edge_j, graph.measurements, info,
                                  strict=True)]


def gtsam_values(poses: np.ndarray, dim: int):  # noqa: ANN201 - gtsam type
    """``gtsam.Values`` holding ``poses`` at keys ``0..N-1``."""
    import gtsam

    values = gtsam.Values()
    for k, pose in enumerate(poses):
        values.insert(k, gtsam_pose(pose, dim))
    return values


def gtsam_poses(values, dim: int) -> np.ndarray:  # noqa: ANN001 - gtsam type
    """Our poses ``(N, p)`` from ``gtsam.Values`` with keys ``0..N-1``."""
    import gtsam

    if dim == 2:
        poses = np.array(gtsam.utilities.extractPose2(values), dtype=float)
        poses[:, 2] = se2.wrap_angle(poses[:, 2])
    else:
        raw = np.asarray(gtsam.utilities.extractPose3(values), dtype=float)  # R row-major, t
        quat = se3.matrix_to_quat(raw[:, :9].reshape(-1, 3, 3))
        poses = np.concatenate([raw[:, 9:12], quat], axis=1)
    ids = np.array(list(values.keys()), dtype=np.int64)
    return poses[np.argsort(ids, kind="stable")]


@dataclass
class Isam2Feed:
    """GTSAM iSAM2 fed the same stream, one ``update`` + one estimate per tick."""

    stream: Stream
    relinearize_threshold: float = 0.1
    relinearize_skip: int = 1
    params: str = ""
    estimate: object = None
    fed: int = 0
    _isam: object = field(default=None, repr=False)
    _factors: list = field(default_factory=list, repr=False)
    _odom: list = field(default_factory=list, repr=False)
    _prior: object = field(default=None, repr=False)

    def __post_init__(self) -> None:
        """Build the factors and the solver (untimed)."""
        import gtsam

        dim = self.stream.dim
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.relinearize_threshold)
        params.relinearizeSkip = self.relinearize_skip
        self._isam = gtsam.ISAM2(params)
        self.params = (
            f"ISAM2Params(): relinearizeThreshold={self.relinearize_threshold}, "
            f"relinearizeSkip={self.relinearize_skip}, other fields default "
            f"({params.getFactorization()} factorization, "
            f"cacheLinearizedFactors={params.cacheLinearizedFactors})")
        graph = self.stream.graph
        self._factors = gtsam_factors(graph)
        self._odom = [gtsam_pose(z, dim) for z in graph.measurements[self.stream.odom_edge]]
        size = group(dim).TANGENT_SIZE
        prior = gtsam.PriorFactorPose2 if dim == 2 else gtsam.PriorFactorPose3
        self._prior = prior(0, gtsam_pose(group(dim).identity(), dim),
                            gtsam.noiseModel.Isotropic.Sigma(size, PRIOR_SIGMA))

    def _new_data(self, upto: int):  # noqa: ANN202 - gtsam types
        """The factors and initial values of vertices ``fed..upto-1`` (untimed)."""
        import gtsam

        stream, dim = self.stream, self.stream.dim
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        start = self.fed
        if start == 0:
            graph.add(self._prior)
            values.insert(0, gtsam_pose(group(dim).identity(), dim))
            previous = values.atPose2(0) if dim == 2 else values.atPose3(0)
            start = 1
        else:
            at = self.estimate.atPose2 if dim == 2 else self.estimate.atPose3
            previous = at(start - 1)
        for k in range(start, upto):
            graph.add(self._factors[int(stream.odom_edge[k - 1])])
            previous = previous.compose(self._odom[k - 1])
            values.insert(k, previous)
        for k in range(self.fed, upto):
            for e in stream.loops_at[k]:
                graph.add(self._factors[int(stream.loop_edge[e])])
        return graph, values

    def tick(self, upto: int) -> IsamTick:
        """One ``update`` with vertices ``fed..upto-1`` and their factors, one estimate."""
        graph, values = self._new_data(upto)
        w0, c0 = time.perf_counter(), time.process_time()
        self._isam.update(graph, values)
        w1 = time.perf_counter()
        self.estimate = self._isam.calculateEstimate()
        w2, c2 = time.perf_counter(), time.process_time()
        self.fed = upto
        return IsamTick(keyframes=upto, factors=int(graph.size()), wall_ms=1e3 * (w2 - w0),
                        cpu_ms=1e3 * (c2 - c0), update_ms=1e3 * (w1 - w0),
                        estimate_ms=1e3 * (w2 - w1))

    def poses(self) -> np.ndarray:
        """The current estimate in our convention."""
        return gtsam_poses(self.estimate, self.stream.dim)


def check_readg2o_factors(stream: Stream) -> dict[str, object]:
    """``gtsam.readG2o``'s factors vs the file's edges: count and endpoint pairs.

    Only the edges among the streamed vertices are compared (``--max-poses``).
    """
    import gtsam

    factors, _ = gtsam.readG2o(str(stream.path), stream.dim == 3)
    pairs = []
    for k in range(factors.size()):
        keys = list(factors.at(k).keys())
        if len(keys) == 2 and max(keys) < stream.num_poses:
            pairs.append(tuple(int(x) for x in keys))
    ours = sorted(zip(stream.graph.edge_i.tolist(), stream.graph.edge_j.tolist(), strict=True))
    return {"readg2o_factors": int(factors.size()), "readg2o_in_prefix": len(pairs),
            "file_edges": stream.graph.num_edges, "same_pairs": sorted(pairs) == ours}
