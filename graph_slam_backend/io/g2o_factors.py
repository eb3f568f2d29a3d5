"""Reading and writing g2o files with points and priors (a :class:`FactorGraph`).

The pose-graph tags are read by :mod:`graph_slam_backend.io.g2o`; this module adds, field
for field as g2o reads them (``read()`` of each type, then ``readInformationMatrix``: the
upper triangle row by row):

* ``VERTEX_XY id x y`` (2D point), ``VERTEX_TRACKXYZ id x y z`` (3D point).
* ``EDGE_SE2_XY pose point x y I11 I12 I22``: the point in the robot frame.
* ``EDGE_SE3_TRACKXYZ pose point param x y z`` + 6 information entries: the point in the
  frame of the sensor ``X P``, ``P`` the ``PARAMS_SE3OFFSET`` with id ``param``.
* ``PARAMS_SE3OFFSET id x y z qx qy qz qw``: a sensor pose in the body frame (its
  quaternion normalized on reading, as g2o does).
* ``EDGE_PRIOR_SE2 pose x y theta`` + 6 information entries.
* ``EDGE_PRIOR_SE2_XY pose x y I11 I12 I22``.
* ``EDGE_SE3_PRIOR pose param x y z qx qy qz qw`` + 21 information entries (error over
  ``X P``).
* ``EDGE_SE3_XYZ_PRIOR pose param x y z`` + 6 information entries (g2o's error ignores the
  offset; so does ours, the id is kept and written back).
* ``LANDMARK2 pose landmark x y I11 I12 I22`` (read, never written): the layout of GTSAM's
  ``cityTrees_reduced_1k.g2o`` / ``victoriaPark_reduced_1k.g2o``, an ``EDGE_SE2_XY`` whose
  landmark ids are their own namespace (they repeat pose ids) and whose three numbers are
  the information (as the odometry's beside them; GTSAM's ``readG2o`` skips these lines).

Checked against RainerKuemmerle/g2o: ``types_slam2d.cpp`` and ``types_slam3d.cpp`` (tag
names: note ``EDGE_SE3_XYZ_PRIOR``), ``vertex_point_xy.cpp``, ``vertex_pointxyz.cpp``,
``edge_se2_pointxy.cpp``, ``edge_se2_prior.cpp``, ``edge_se2_xyprior.cpp``,
``edge_se3_pointxyz.cpp``, ``edge_se3_prior.cpp``, ``edge_se3_xyzprior.cpp``,
``parameter_se3_offset.cpp`` (field order; errors and Jacobians are in
:mod:`graph_slam_backend.solver.point_factors` and ``prior_factors``).

Missing vertices (GTSAM's landmark files have none): in a file without any pose vertex
line, every pose starts at the composition of the pose-pose measurements along a
breadth-first spanning tree from the smallest pose id, which starts at the origin (GTSAM's
``load2D`` composes the same way, in file order: the same on an odometry chain); a point
without a vertex line starts where its first observation puts it (``X P z``, g2o's
``initialEstimate``). A file that defines some pose vertices and names another pose is an
error. Written back, every vertex is written; a point id that repeats a pose id
(``LANDMARK2``) is written as ``id + max pose id + 1``, since g2o has one id space.
"""

from __future__ import annotations

import logging
import os

import numpy as np

from graph_slam_backend.geometry import se2, se3
from graph_slam_backend.graph.factor_graph import IDENTITY_OFFSET, FactorGraph
from graph_slam_backend.graph.pose_graph import GraphError, PoseGraph
from graph_slam_backend.io.atomic_file import atomic_write_text
from graph_slam_backend.io.g2o import (
    G2oReport,
    format_g2o,
    parse_g2o,
    read_parsed,
)
from graph_slam_backend.io.g2o_rows import FACTOR_TAGS, FactorRows, collect_rows, upper

LOG = logging.getLogger(__name__)


def has_factor_tags(text: str) -> bool:
    """Whether g2o text holds any tag of this module (else it is a plain pose graph)."""
    return any(tag in text for tag in FACTOR_TAGS)


def _spanning_poses(dim: int, ids: np.ndarray, edges: np.ndarray, z: np.ndarray
                    ) -> np.ndarray:
    """Return poses of ``ids`` composed along a breadth-first spanning tree of the edges."""
    group = se2 if dim == 2 else se3
    poses = np.tile(group.identity(), (ids.shape[0], 1))
    index = {v: k for k, v in enumerate(ids.tolist())}
    adjacent: dict[int, list] = {}
    for row, (a, b) in enumerate(edges.tolist()):
        adjacent.setdefault(a, []).append((b, row, False))
        adjacent.setdefault(b, []).append((a, row, True))
    seen = np.zeros(ids.shape[0], bool)
    for root in ids.tolist():
        if seen[index[root]]:
            continue
        seen[index[root]] = True
        queue = [root]
        while queue:
            a = queue.pop(0)
            for b, row, reverse in adjacent.get(a, ()):
                if not seen[index[b]]:
                    step = group.inverse(z[row]) if reverse else z[row]
                    poses[index[b]] = group.compose(poses[index[a]], step)
                    seen[index[b]] = True
                    queue.append(b)
    return poses


def _vertex_lines(dim: int, rows: FactorRows, pose_lines: list[str]) -> list[str]:
    """Return ``VERTEX`` lines for the poses of a file that has none (else nothing).

    A file that defines some poses and names another is left to fail on the unknown pose.
    """
    vtag, etag = ("VERTEX_SE2", "EDGE_SE2") if dim == 2 else ("VERTEX_SE3:QUAT",
                                                               "EDGE_SE3:QUAT")
    defined, edges, meas = set(), [], []
    p = 3 if dim == 2 else 7
    for line in filter(None, pose_lines):
        tokens = line.split()
        if tokens[0] == vtag:
            defined.add(int(tokens[1]))
        elif tokens[0] == etag:
            edges.append((int(tokens[1]), int(tokens[2])))
            meas.append([float(t) for t in tokens[3:3 + p]])
    named = {i for e in edges for i in e} | set(rows.pose_ids())
    missing = sorted(named - defined)
    if not missing:
        return []
    if defined:  # a g2o file that defines its vertices: a missing one is an error
        return []
    ids = np.array(sorted(named), np.int64)
    z = np.array(meas, float).reshape(-1, p)
    if dim == 3 and z.shape[0]:
        z[:, 3:] = se3.normalize_quat(z[:, 3:])
    poses = _spanning_poses(dim, ids, np.array(edges, np.int64).reshape(-1, 2), z)
    keep = np.isin(ids, missing)
    return [" ".join([vtag, str(v)] + [repr(x) for x in pose])
            for v, pose in zip(ids[keep].tolist(), poses[keep].tolist(), strict=True)]


def parse_factor_graph(text: str, indefinite: str = "repair"
                       ) -> tuple[FactorGraph, G2oReport]:
    """Parse g2o text with points and priors into a :class:`FactorGraph`.

    Raises
    ------
    G2oParseError
        On a malformed line, a factor naming an unknown pose, point or parameter, or a
        point with neither a vertex line nor an observation.

    """
    rows, pose_lines = collect_rows(text)
    dim = rows.dimension(pose_lines)
    pose_lines = pose_lines + _vertex_lines(dim, rows, pose_lines)
    poses, report = parse_g2o("\n".join(pose_lines) + "\n", indefinite)
    report.unknown_tags.update(rows.unknown)
    graph = FactorGraph(poses, offsets=rows.offsets)
    rows.fill(graph)
    report.vertices, report.edges = poses.num_poses + graph.num_points, graph.num_factors
    return graph, report


def read_factor_graph(path: str | os.PathLike, report: G2oReport | None = None,
                      indefinite: str = "repair") -> FactorGraph:
    """Read a g2o file (any of the tags of this module and :mod:`~.g2o`)."""
    return read_parsed(path, parse_factor_graph, report, indefinite)


def read_g2o_graph(path: str | os.PathLike, report: G2oReport | None = None,
                   indefinite: str = "repair") -> PoseGraph | FactorGraph:
    """Read a g2o file once, as the kind of graph it holds.

    A :class:`FactorGraph` when it has points or priors, else the :class:`PoseGraph` of
    :func:`graph_slam_backend.io.g2o.read_g2o`.
    """
    return read_parsed(path, parse_any_graph, report, indefinite)


def parse_any_graph(text: str, indefinite: str = "repair"
                    ) -> tuple[PoseGraph | FactorGraph, G2oReport]:
    """Parse g2o text as a :class:`FactorGraph` when it has points or priors, else a pose graph."""
    return (parse_factor_graph if has_factor_tags(text) else parse_g2o)(text, indefinite)


def _written_point_ids(graph: FactorGraph) -> np.ndarray:
    ids = graph.point_ids
    pose_ids = graph.poses.vertex_ids
    if ids.size and pose_ids.size and np.isin(ids, pose_ids).any():
        return ids + int(pose_ids.max()) + 1
    return ids


def _numbers(values: np.ndarray) -> list[str]:
    return [repr(float(v)) for v in values]


def format_factor_graph(graph: FactorGraph) -> str:
    """Return the g2o text of a factor graph (17 significant digits).

    Raises
    ------
    GraphError
        When the graph has bearing-range observations: g2o has no tag for them (they are
        written to TORO-style files, :mod:`graph_slam_backend.io.toro_landmarks`).

    """
    if graph.bearing_ranges.count:
        raise GraphError("bearing-range observations have no g2o tag; write a .graph file")
    pose_text = format_g2o(graph.poses).splitlines()
    fix = [line for line in pose_text if line.startswith("FIX")]
    lines = [line for line in pose_text if not line.startswith("FIX")]
    dim, vids = graph.dim, graph.poses.vertex_ids
    pids = _written_point_ids(graph)
    vtag = "VERTEX_XY" if dim == 2 else "VERTEX_TRACKXYZ"
    lines += [" ".join([vtag, str(i)] + _numbers(p)) for i, p in zip(
        pids.tolist(), graph.points, strict=True)]
    for pid, off in sorted(graph.offsets.items()):
        lines.append(" ".join(["PARAMS_SE3OFFSET", str(pid)] + _numbers(off)))
    obs = graph.observations
    for k in range(obs.count):
        head = [str(vids[obs.pose[k]]), str(pids[obs.point[k]])]
        tag = "EDGE_SE2_XY" if dim == 2 else "EDGE_SE3_TRACKXYZ"
        if dim == 3:
            head.append(str(obs.param_id[k]))
        lines.append(" ".join([tag] + head + _numbers(obs.measurement[k])
                              + _numbers(upper(obs.information[k]))))
    for priors, tag in ((graph.pose_priors, "EDGE_PRIOR_SE2" if dim == 2 else "EDGE_SE3_PRIOR"),
                        (graph.position_priors,
                         "EDGE_PRIOR_SE2_XY" if dim == 2 else "EDGE_SE3_XYZ_PRIOR")):
        for k in range(priors.count):  # the 3D tags name their offset parameter
            head = [str(vids[priors.pose[k]])] + ([] if dim == 2 else [str(priors.param_id[k])])
            lines.append(" ".join([tag] + head + _numbers(priors.measurement[k])
                                  + _numbers(upper(priors.information[k]))))
    return "\n".join(lines + fix) + "\n"


def write_factor_graph(graph: FactorGraph, path: str | os.PathLike) -> None:
    """Write a factor graph as g2o, atomically."""
    atomic_write_text(path, format_factor_graph(graph))


__all__ = ["IDENTITY_OFFSET", "format_factor_graph", "has_factor_tags", "parse_factor_graph",
           "read_factor_graph", "read_g2o_graph", "write_factor_graph"]
