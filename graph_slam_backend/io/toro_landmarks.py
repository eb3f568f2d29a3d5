"""GTSAM's landmark lines in TORO-style ``.graph`` files: ``BR``, ``LANDMARK``, ``VERTEX_XY``.

GTSAM's ``load2D`` (``gtsam/slam/dataset.cpp`` at 0ffe6c9: ``ParseMeasurement<BearingRange2D>``,
``parseVertexLandmark``, and the loop of ``load2D`` that starts missing variables) reads,
beside ``VERTEX2``/``EDGE2`` (:mod:`graph_slam_backend.io.toro`):

* ``BR pose landmark bearing range bearing_std range_std``: a 2D bearing-range
  observation of landmark ``landmark`` (its own id space, GTSAM's ``L(id)``), information
  ``diag(1 / bearing_std^2, 1 / range_std^2)``.
* ``LANDMARK pose landmark x y v1 v2 v3``: a point in the robot frame, which GTSAM turns
  into a bearing-range observation: ``bearing = atan2(y, x)``, ``range = |(x, y)|``, and,
  when ``|v1 - v3| < 1e-4``, ``bearing_std = sqrt(v1 / 10)``, ``range_std = sqrt(v1)``
  (GTSAM's comment: the x-y covariance taken at a range of 10 m), else both 1. Read so, to
  solve the problem GTSAM solves; written back as ``BR``.
* ``VERTEX_XY id x y``: a landmark's estimate. A landmark without one starts where its
  first observation puts it (``X (range cos bearing, range sin bearing)``), as in GTSAM.

Written: the pose graph as :func:`~graph_slam_backend.io.toro.format_toro` writes it, then
``VERTEX_XY`` for every landmark and ``BR`` for every observation (17 digits; a
non-diagonal information cannot be written as ``BR`` and is refused). ``EDGE2``'s
information frame is ``frame`` as in :mod:`~graph_slam_backend.io.toro` (GTSAM's own
reading of the example files is ``frame="gtsam"``).
"""

from __future__ import annotations

import os

import numpy as np

from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.io.atomic_file import atomic_write_text
from graph_slam_backend.io.g2o import (
    G2oParseError,
    G2oReport,
    parse_floats,
    parse_vertex_id,
    read_parsed,
)
from graph_slam_backend.io.toro import ToroParseError, format_toro, parse_toro

LANDMARK_TAGS = ("BR", "LANDMARK", "VERTEX_XY")


def has_landmark_lines(text: str) -> bool:
    """Whether TORO text holds any of :data:`LANDMARK_TAGS` at the start of a line."""
    return any(line.split(maxsplit=1)[:1] in (["BR"], ["LANDMARK"], ["VERTEX_XY"])
               for line in text.splitlines())


def _landmark_rows(text: str) -> tuple[list[str], dict, list]:
    """Return the text without landmark lines, the landmark vertices, the observations."""
    kept, vertices, rows = [], {}, []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        tag = tokens[0] if tokens else ""
        if tag not in LANDMARK_TAGS:
            kept.append(line)
            continue
        kept.append("")  # keep the line numbers of the rest
        try:
            if tag == "VERTEX_XY":
                vid = parse_vertex_id(tokens[1] if len(tokens) > 1 else "", number, tag)
                vertices[vid] = parse_floats(tokens[2:], 2, number, tag)
                continue
            ids = [parse_vertex_id(t, number, tag) for t in tokens[1:3]]
            if len(ids) < 2:
                raise G2oParseError(f"{tag} needs a pose and a landmark id", number)
            values = parse_floats(tokens[3:], 4 if tag == "BR" else 5, number, tag)
        except G2oParseError as exc:
            raise ToroParseError(str(exc)) from None
        rows.append((ids[0], ids[1], _bearing_range(tag, values), number))
    return kept, vertices, rows


def _bearing_range(tag: str, values: list[float]) -> tuple[float, float, float, float]:
    """Return ``(bearing, range, bearing_std, range_std)`` of a line, as GTSAM reads it."""
    if tag == "BR":
        return values[0], values[1], values[2], values[3]
    x, y, v1, _, v3 = values
    stds = (np.sqrt(v1 / 10.0), np.sqrt(v1)) if abs(v1 - v3) < 1e-4 else (1.0, 1.0)
    return float(np.arctan2(y, x)), float(np.hypot(x, y)), float(stds[0]), float(stds[1])


def parse_toro_landmarks(text: str, frame: str = "toro", indefinite: str = "repair"
                         ) -> tuple[FactorGraph, G2oReport]:
    """Parse a TORO-style file with GTSAM's landmark lines into a :class:`FactorGraph`."""
    kept, vertices, rows = _landmark_rows(text)
    poses, report = parse_toro("\n".join(kept) + "\n", frame, indefinite)
    if poses.dim != 2:
        raise ToroParseError("BR and LANDMARK lines are 2D")
    graph = FactorGraph(poses)
    if not rows and not vertices:
        return graph, report
    table = np.array([r[2] for r in rows], float).reshape(-1, 4)
    pose_ids = np.array([r[0] for r in rows], np.int64)
    point_ids = np.array([r[1] for r in rows], np.int64)
    for vid, number in zip(pose_ids.tolist(), [r[3] for r in rows], strict=True):
        if not poses.has_vertex(vid):
            raise ToroParseError(f"line {number}: a landmark line names unknown pose {vid}")
    pose_index = np.array([poses.index_of(v) for v in pose_ids.tolist()], np.int64)
    ids = np.unique(np.concatenate([np.array(sorted(vertices), np.int64), point_ids]))
    points = np.full((ids.shape[0], 2), np.nan)
    for vid, xy in vertices.items():
        points[np.searchsorted(ids, vid)] = xy
    point_index = np.searchsorted(ids, point_ids)
    first = np.unique(point_index, return_index=True)[1]
    unset = np.isnan(points[point_index[first], 0])
    x = poses.poses[pose_index[first]]
    local = table[first, 1:2] * np.column_stack([np.cos(table[first, 0]),
                                                 np.sin(table[first, 0])])
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    world = np.column_stack([x[:, 0] + c * local[:, 0] - s * local[:, 1],
                             x[:, 1] + s * local[:, 0] + c * local[:, 1]])
    points[point_index[first][unset]] = world[unset]
    graph.add_points(points, ids)
    info = np.zeros((table.shape[0], 2, 2))
    info[:, 0, 0], info[:, 1, 1] = 1.0 / table[:, 2] ** 2, 1.0 / table[:, 3] ** 2
    graph.add_bearing_ranges(pose_index, point_index, table[:, :2], info)
    for tag in ("BR", "LANDMARK", "VERTEX_XY"):
        report.unknown_tags.pop(tag, None)
    report.vertices, report.edges = poses.num_poses + graph.num_points, graph.num_factors
    return graph, report


def read_toro_landmarks(path: str | os.PathLike, report: G2oReport | None = None,
                        frame: str = "toro", indefinite: str = "repair") -> FactorGraph:
    """Read a TORO-style file with GTSAM's landmark lines."""
    return read_parsed(path, parse_toro_landmarks, report, frame, indefinite,
                       error=ToroParseError)


def format_toro_landmarks(graph: FactorGraph, frame: str = "toro") -> str:
    """Return the text of a 2D factor graph with bearing-range observations (see above)."""
    if graph.observations.count or graph.pose_priors.count or graph.position_priors.count:
        raise ToroParseError("only poses, landmarks and bearing-range observations can be "
                             "written as a TORO-style file")
    br = graph.bearing_ranges
    off = br.information[:, 0, 1]
    if np.any(off != 0.0):
        raise ToroParseError("a bearing-range information is not diagonal: BR cannot hold it")
    lines = [format_toro(graph.poses, frame).rstrip("\n")]
    lines += [" ".join(["VERTEX_XY", str(i)] + [repr(float(v)) for v in p])
              for i, p in zip(graph.point_ids.tolist(), graph.points, strict=True)]
    stds = 1.0 / np.sqrt(np.stack([br.information[:, 0, 0], br.information[:, 1, 1]], 1))
    vids = graph.poses.vertex_ids
    lines += [" ".join(["BR", str(vids[p]), str(graph.point_ids[q])]
                       + [repr(float(v)) for v in (*z, *sd)])
              for p, q, z, sd in zip(br.pose, br.point, br.measurement, stds, strict=True)]
    return "\n".join(lines) + "\n"


def write_toro_landmarks(graph: FactorGraph, path: str | os.PathLike, frame: str = "toro"
                         ) -> None:
    """Write :func:`format_toro_landmarks` atomically."""
    atomic_write_text(path, format_toro_landmarks(graph, frame))
