"""The rows of the g2o point and prior tags, parsed and then added to a factor graph at once.

:func:`collect_rows` splits g2o text into the pose-graph lines (for
:func:`graph_slam_backend.io.g2o.parse_g2o`) and the rows of the tags of
:mod:`graph_slam_backend.io.g2o_factors` (whose docstring gives every field), each parsed
with its line number; :meth:`FactorRows.fill` turns the rows into the factor graph's arrays
(ids to indices, one array per kind).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from graph_slam_backend.geometry import se3
from graph_slam_backend.graph.factor_graph import FactorGraph
from graph_slam_backend.io.g2o import (
    G2oParseError,
    parse_floats,
    parse_vertex_id,
    upper_to_matrix,
)
from graph_slam_backend.solver.point_factors import observation_estimate


@dataclass(frozen=True)
class TagSpec:
    """One tag's layout: dimension (0: either), vertex ids, a parameter id, numbers."""

    dim: int
    ids: int
    param: bool
    values: int


FACTOR_TAGS = {
    "VERTEX_XY": TagSpec(2, 1, False, 2),
    "VERTEX_TRACKXYZ": TagSpec(3, 1, False, 3),
    "EDGE_SE2_XY": TagSpec(2, 2, False, 5),
    "LANDMARK2": TagSpec(2, 2, False, 5),
    "EDGE_SE3_TRACKXYZ": TagSpec(3, 2, True, 9),
    "PARAMS_SE3OFFSET": TagSpec(0, 1, False, 7),
    "EDGE_PRIOR_SE2": TagSpec(2, 1, False, 9),
    "EDGE_PRIOR_SE2_XY": TagSpec(2, 1, False, 5),
    "EDGE_SE3_PRIOR": TagSpec(3, 1, True, 28),
    "EDGE_SE3_XYZ_PRIOR": TagSpec(3, 1, True, 9),
}
POSE_TAGS = {"VERTEX_SE2": 2, "EDGE_SE2": 2, "VERTEX_SE3:QUAT": 3, "EDGE_SE3:QUAT": 3,
             "FIX": 0}
_OBSERVATIONS = ("EDGE_SE2_XY", "LANDMARK2", "EDGE_SE3_TRACKXYZ")
_VERTICES = ("VERTEX_XY", "VERTEX_TRACKXYZ")


def upper(matrix: np.ndarray) -> np.ndarray:
    """Return the upper triangle of a square matrix, row by row."""
    return matrix[np.triu_indices(matrix.shape[-1])]


@dataclass
class _Rows:
    ids: list = field(default_factory=list)
    params: list = field(default_factory=list)
    values: list = field(default_factory=list)
    lines: list = field(default_factory=list)


@dataclass
class FactorRows:
    """The parsed rows of every point and prior tag, by tag."""

    by_tag: dict[str, _Rows] = field(default_factory=dict)
    offsets: dict[int, np.ndarray] = field(default_factory=dict)
    unknown: dict[str, int] = field(default_factory=dict)
    dim: int | None = None

    def add(self, tag: str, tokens: list[str], number: int) -> None:
        """Parse one line of a tag of :data:`FACTOR_TAGS`."""
        spec = FACTOR_TAGS[tag]
        if spec.dim:
            if self.dim is not None and self.dim != spec.dim:
                raise G2oParseError(f"{tag} mixes {spec.dim}D with {self.dim}D content", number)
            self.dim = spec.dim
        head = spec.ids + spec.param
        if len(tokens) < 1 + head:
            raise G2oParseError(f"{tag} needs {head} ids", number)
        ids = [parse_vertex_id(t, number, tag) for t in tokens[1:1 + spec.ids]]
        values = parse_floats(tokens[1 + head:], spec.values, number, tag)
        if tag == "PARAMS_SE3OFFSET":
            off = np.array(values, float)
            off[3:] = se3.normalize_quat(off[3:])
            self.offsets[ids[0]] = off
            return
        rows = self.by_tag.setdefault(tag, _Rows())
        rows.ids.append(ids)
        rows.params.append(parse_vertex_id(tokens[1 + spec.ids], number, tag)
                           if spec.param else 0)
        rows.values.append(values)
        rows.lines.append(number)

    def dimension(self, pose_lines: list[str]) -> int:
        """Return the file's dimension (its pose tags', else its factor tags')."""
        for line in filter(None, pose_lines):
            dim = POSE_TAGS[line.split(maxsplit=1)[0]]
            if dim:
                if self.dim is not None and dim != self.dim:
                    raise G2oParseError(f"{dim}D poses with {self.dim}D points or priors")
                return dim
        if self.dim is None:
            raise G2oParseError("no pose found")
        return self.dim

    def _arrays(self, tag: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        rows = self.by_tag.get(tag, _Rows())
        spec = FACTOR_TAGS[tag]
        return (np.array(rows.ids, np.int64).reshape(-1, spec.ids),
                np.array(rows.params, np.int64), np.array(rows.values, float).reshape(
                    -1, spec.values), rows.lines)

    def pose_ids(self) -> list[int]:
        """Every pose id the factors name."""
        out: list[int] = []
        for tag, rows in self.by_tag.items():
            if tag not in _VERTICES:
                out.extend(r[0] for r in rows.ids)
        return out

    def _pose_index(self, graph: FactorGraph, ids: np.ndarray, lines: list) -> np.ndarray:
        known = graph.poses.vertex_ids
        if not ids.size:
            return np.zeros(0, np.int64)
        if not known.size:
            raise G2oParseError(f"a factor names unknown pose {ids[0]}", lines[0])
        order = np.argsort(known)
        at = np.minimum(np.searchsorted(known[order], ids), known.shape[0] - 1)
        ok = known[order][at] == ids
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise G2oParseError(f"a factor names unknown pose {ids[bad]}", lines[bad])
        return order[at]

    def _offset_rows(self, params: np.ndarray, lines: list) -> np.ndarray:
        out = np.empty((params.shape[0], 7))
        for k, pid in enumerate(params.tolist()):
            if pid not in self.offsets:
                raise G2oParseError(f"unknown PARAMS_SE3OFFSET {pid}", lines[k])
            out[k] = self.offsets[pid]
        return out

    def fill(self, graph: FactorGraph) -> None:
        """Add the points, observations and priors to ``graph`` (poses already in it)."""
        self._fill_points(graph)
        self._fill_priors(graph)

    def _fill_points(self, graph: FactorGraph) -> None:
        dim = graph.dim
        v_ids, _, v_vals, v_lines = self._arrays(_VERTICES[dim - 2])
        pose, point, z, info, offset, params, lines = [], [], [], [], [], [], []
        for tag in _OBSERVATIONS:
            if FACTOR_TAGS[tag].dim != dim:
                continue
            ids, par, vals, ln = self._arrays(tag)
            pose.append(self._pose_index(graph, ids[:, 0], ln))
            point.append(ids[:, 1])
            z.append(vals[:, :dim])
            info.append(upper_to_matrix(vals[:, dim:], dim))
            offset.append(self._offset_rows(par, ln) if dim == 3 else
                          np.tile(np.array([0, 0, 0, 0, 0, 0, 1.0]), (ids.shape[0], 1)))
            params.append(par)
            lines += ln
        pose_i, point_id = np.concatenate(pose), np.concatenate(point)
        z_all, offsets = np.concatenate(z), np.concatenate(offset)
        ids = np.unique(np.concatenate([v_ids[:, 0], point_id]))
        if np.unique(v_ids[:, 0]).shape[0] != v_ids.shape[0]:
            raise G2oParseError("a point vertex id is defined twice", v_lines[0])
        points = np.full((ids.shape[0], dim), np.nan)
        points[np.searchsorted(ids, v_ids[:, 0])] = v_vals
        point_i = np.searchsorted(ids, point_id)
        unset = np.isnan(points[:, 0])
        if unset.any():  # a point without a vertex line: where its first observation puts it
            first = np.unique(point_i, return_index=True)[1]
            guess = observation_estimate(dim, graph.poses.poses, pose_i[first], z_all[first],
                                         offsets[first])
            points[point_i[first]] = np.where(unset[point_i[first], None], guess,
                                              points[point_i[first]])
        graph.add_points(points, ids)
        _check_information(np.concatenate(info), lines)
        graph.add_observations(pose_i, point_i, z_all, np.concatenate(info), offsets,
                               np.concatenate(params))

    def _fill_priors(self, graph: FactorGraph) -> None:
        dim = graph.dim
        d, p = (3, 3) if dim == 2 else (6, 7)
        tag = "EDGE_PRIOR_SE2" if dim == 2 else "EDGE_SE3_PRIOR"
        ids, par, vals, ln = self._arrays(tag)
        if ids.shape[0]:
            meas = vals[:, :p].copy()
            if dim == 3:
                meas[:, 3:] = se3.normalize_quat(meas[:, 3:])
            info = upper_to_matrix(vals[:, p:], d)
            _check_information(info, ln)
            offsets = self._offset_rows(par, ln) if dim == 3 else None
            graph.add_pose_priors(self._pose_index(graph, ids[:, 0], ln), meas, info,
                                  offsets, par)
        tag = "EDGE_PRIOR_SE2_XY" if dim == 2 else "EDGE_SE3_XYZ_PRIOR"
        ids, par, vals, ln = self._arrays(tag)
        if ids.shape[0]:
            if dim == 3:
                self._offset_rows(par, ln)  # the parameter must exist, as in g2o
            info = upper_to_matrix(vals[:, dim:], dim)
            _check_information(info, ln)
            graph.add_position_priors(self._pose_index(graph, ids[:, 0], ln), vals[:, :dim],
                                      info, par)


def _check_information(info: np.ndarray, lines: list) -> None:
    """Refuse an information matrix with a negative eigenvalue (semi-definite is allowed)."""
    if not info.shape[0]:
        return
    eig = np.linalg.eigvalsh(info)
    bad = eig[:, 0] < -1e-12 * np.maximum(np.abs(eig[:, -1]), 1.0)
    if bad.any():
        raise G2oParseError("information matrix is not positive semi-definite",
                            lines[int(np.flatnonzero(bad)[0])])


def collect_rows(text: str) -> tuple[FactorRows, list[str]]:
    """Split g2o text into the parsed factor rows and the pose-graph lines.

    The pose-graph lines keep their line numbers: every other line is left empty.
    """
    rows = FactorRows()
    pose_lines = []
    for number, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        tag = tokens[0] if tokens else "#"
        if tag in POSE_TAGS:
            pose_lines.append(raw)
            continue
        pose_lines.append("")
        if tag.startswith("#"):
            continue
        if tag in FACTOR_TAGS:
            rows.add(tag, tokens, number)
        else:
            rows.unknown[tag] = rows.unknown.get(tag, 0) + 1
    return rows, pose_lines
