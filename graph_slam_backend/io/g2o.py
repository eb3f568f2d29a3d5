"""Reading and writing g2o files (2D and 3D pose graphs).

The tags read and written, field for field (nothing else is read; no other tag is written):

* ``VERTEX_SE2 id x y theta``: a 2D pose, theta in radians.
* ``EDGE_SE2 id1 id2 x y theta`` followed by the 6 upper-triangular entries of the
  information over ``(x, y, theta)``, row by row (``I11 I12 I13 I22 I23 I33``).
* ``VERTEX_SE3:QUAT id x y z qx qy qz qw``: a 3D pose, translation and unit quaternion
  (a norm off 1 by more than 1e-3 is an error; otherwise it is renormalized).
* ``EDGE_SE3:QUAT id1 id2 x y z qx qy qz qw`` followed by the 21 upper-triangular entries
  of the information, row by row, over g2o's error ``(x, y, z, qx, qy, qz)`` (translation,
  then the vector part of the error quaternion).
* ``FIX id [id ...]``: holds the named vertices fixed.  Written once, after the vertices
  and edges, with every fixed id (g2o writes one ``FIX id`` after each fixed vertex; its
  reader takes any number of ids per line, as this one does).

An edge measures ``X_id1^-1 X_id2``.  Lines whose first word starts with ``#`` are
comments; any other tag is skipped, counted and reported here (a warning through
:mod:`logging` and in :attr:`G2oReport.unknown_tags`).  The point and prior tags
(``VERTEX_XY``, ``EDGE_SE2_XY``, ``VERTEX_TRACKXYZ``, ``EDGE_SE3_TRACKXYZ``,
``PARAMS_SE3OFFSET``, ``EDGE_PRIOR_SE2``, ``EDGE_PRIOR_SE2_XY``, ``EDGE_SE3_PRIOR``,
``EDGE_SE3_XYZ_PRIOR``, and GTSAM's ``LANDMARK2``) are read and written by
:mod:`graph_slam_backend.io.g2o_factors` into a
:class:`~graph_slam_backend.graph.factor_graph.FactorGraph`; ``optimize`` takes that reader
when a file holds any of them.  Malformed lines raise
:class:`G2oParseError` naming the line.  Checked against RainerKuemmerle/g2o:
``types_slam2d.cpp``/``types_slam3d.cpp`` (tag names), ``vertex_se2.cpp``,
``edge_se2.cpp``, ``vertex_se3.cpp``, ``edge_se3.cpp`` (field order; the measurement,
then ``BaseEdge::readInformationMatrix``: upper triangle row by row),
``optimizable_graph.cpp`` (``FIX``, ``#`` comments).  TORO ``.graph`` files:
:mod:`graph_slam_backend.io.toro`.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graph_slam_backend.geometry import se3
from graph_slam_backend.graph.pose_graph import EdgeKind, GraphError, PoseGraph
from graph_slam_backend.io.atomic_file import atomic_write_text

LOG = logging.getLogger(__name__)

_VERTEX_TAGS = {"VERTEX_SE2": 2, "VERTEX_SE3:QUAT": 3}
_EDGE_TAGS = {"EDGE_SE2": 2, "EDGE_SE3:QUAT": 3}
_POSE_FIELDS = {2: 3, 3: 7}
_TRIANGLE_FIELDS = {2: 6, 3: 21}
#: Vertex ids are stored as int64.
MAX_VERTEX_ID = np.iinfo(np.int64).max


class G2oParseError(ValueError):
    """A g2o file that cannot be read; ``line_number`` is 1-based (0 when not line-bound)."""

    def __init__(self, message: str, line_number: int = 0) -> None:
        self.line_number = line_number
        prefix = f"line {line_number}: " if line_number else ""
        super().__init__(prefix + message)


@dataclass
class G2oReport:
    """What :func:`read_g2o` saw besides the graph."""

    unknown_tags: dict[str, int] = field(default_factory=dict)
    indefinite_information: int = 0
    vertices: int = 0
    edges: int = 0


def parse_floats(tokens: list[str], count: int, line_number: int, tag: str) -> list[float]:
    if len(tokens) != count:
        raise G2oParseError(f"{tag} needs {count} numbers after the tag, got {len(tokens)}",
                            line_number)
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise G2oParseError(f"{tag}: {exc}", line_number) from None
    if not all(math.isfinite(v) for v in values):
        raise G2oParseError(f"{tag}: NaN or inf value", line_number)
    return values


def parse_vertex_id(token: str, line_number: int, tag: str) -> int:
    try:
        value = int(token)
    except ValueError:
        raise G2oParseError(f"{tag}: vertex id {token!r} is not an integer", line_number) from None
    if value < 0:
        raise G2oParseError(f"{tag}: vertex id {value} is negative", line_number)
    if value > MAX_VERTEX_ID:
        raise G2oParseError(f"{tag}: vertex id {value} is larger than {MAX_VERTEX_ID} "
                            "(ids are 64-bit signed integers)", line_number)
    return value


def upper_to_matrix(values: np.ndarray, d: int) -> np.ndarray:
    """Expand upper-triangular rows ``(M, d(d+1)/2)`` to symmetric ``(M, d, d)``."""
    rows, cols = np.triu_indices(d)
    out = np.zeros((values.shape[0], d, d))
    out[:, rows, cols] = values
    out[:, cols, rows] = values
    return out


def _check_quaternions(q: np.ndarray, lines: list[int], what: str) -> np.ndarray:
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
    if bad.size:
        raise G2oParseError(f"{what} quaternion has norm {norms[bad[0]]:.6g}, not 1",
                            lines[bad[0]])
    return se3.renormalize_quat(q)


_TAG_PAIRS = {2: ("VERTEX_SE2", "EDGE_SE2"), 3: ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT")}


def _whole_tables(lines: list[str]) -> tuple | None:
    """Read a plain g2o file (one vertex and one edge tag, nothing else) as whole tables.

    Returns ``(dim, ids, values, lines, edge_ids, edge_values, edge_lines)`` or ``None``
    whenever the file is anything else: other tags, ``FIX``, comments, a wrong count, a
    field that does not parse, a non-finite value, an id out of range.  The line-by-line
    reader then reads it and names what is wrong.  For a plain file both return the same
    graph, value for value: the same lines (``splitlines``), the same tokens (``split``),
    the same ``float`` and ``int`` conversions, here over whole columns at once.
    """
    dim = next((d for d, (vtag, _) in _TAG_PAIRS.items()
                if any(line.startswith(vtag + " ") for line in lines)), None)
    if dim is None:
        return None
    vtag, etag = _TAG_PAIRS[dim]
    is_vertex = np.fromiter((line.startswith(vtag + " ") for line in lines), bool, len(lines))
    is_edge = np.fromiter((line.startswith(etag + " ") for line in lines), bool, len(lines))
    if any(lines[k].strip() for k in np.flatnonzero(~(is_vertex | is_edge)).tolist()):
        return None
    p = _POSE_FIELDS[dim]
    vertices = value_columns([lines[k] for k in np.flatnonzero(is_vertex).tolist()], vtag, 1, p)
    edges = value_columns([lines[k] for k in np.flatnonzero(is_edge).tolist()], etag, 2,
                          p + _TRIANGLE_FIELDS[dim])
    if vertices is None or edges is None:
        return None
    return (dim, vertices[0][:, 0], vertices[1], (np.flatnonzero(is_vertex) + 1).tolist(),
            edges[0], edges[1], (np.flatnonzero(is_edge) + 1).tolist())


#: Rows split into tokens at a time by :func:`value_columns` (its memory: one token object
#: per field of this many rows, not of the whole file).
COLUMN_CHUNK = 8192


def value_columns(rows: list[str], tag: str, num_ids: int, num_values: int
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """Return the ids ``(n, num_ids)`` and values ``(n, num_values)`` of rows, else None.

    Every row must be ``tag``, ``num_ids`` ids in ``0..MAX_VERTEX_ID`` and ``num_values``
    finite numbers.  The tokens of :data:`COLUMN_CHUNK` rows are split at once; with
    ``tag`` exactly once per row and first in every row of the reshaped table, every row
    has the right count.
    """
    ids = np.empty((len(rows), num_ids), np.int64)
    values = np.empty((len(rows), num_values), np.float64)
    for start in range(0, len(rows), COLUMN_CHUNK):
        stop = min(start + COLUMN_CHUNK, len(rows))
        chunk = _chunk_columns(rows[start:stop], tag, num_ids, num_values)
        if chunk is None:
            return None
        ids[start:stop], values[start:stop] = chunk
    if (ids < 0).any() or not np.isfinite(values).all():
        return None
    return ids, values


def _chunk_columns(rows: list[str], tag: str, num_ids: int, num_values: int
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`value_columns` of some rows, before the range checks."""
    width = 1 + num_ids + num_values
    text = " ".join(rows)
    tokens = np.array(text.split(), dtype=object)
    if tokens.shape[0] != len(rows) * width or text.count(tag) != len(rows):
        return None
    table = tokens.reshape(len(rows), width)
    if not (table[:, 0] == tag).all():
        return None
    try:
        ids = np.array(list(map(int, table[:, 1:1 + num_ids].ravel())), np.int64)
        values = np.array(list(map(float, table[:, 1 + num_ids:].ravel())), np.float64)
    except (ValueError, OverflowError):
        return None
    return ids.reshape(len(rows), num_ids), values.reshape(len(rows), num_values)


def parse_g2o(text: str, indefinite: str = "repair") -> tuple[PoseGraph, G2oReport]:
    """Parse g2o text into a :class:`PoseGraph`.

    ``indefinite`` says what to do with information matrices that are not positive definite:
    ``"repair"``, ``"keep"`` or ``"error"`` (see :func:`_handle_indefinite`).

    Raises
    ------
    G2oParseError
        On a malformed line, mixed 2D/3D content, a duplicate or unknown vertex, a non-unit
        quaternion, or an information matrix that is not positive definite.

    """
    if indefinite not in INDEFINITE_POLICIES:
        raise ValueError(f"indefinite must be one of {INDEFINITE_POLICIES}, got {indefinite!r}")
    report = G2oReport()
    lines = text.splitlines()
    tables = _whole_tables(lines)
    if tables is not None:  # a plain file: column by column, not line by line
        graph = build_graph(*tables, [], report, indefinite)
        report.vertices, report.edges = graph.num_poses, graph.num_edges
        return graph, report
    dim = None
    v_ids, v_vals, v_lines = [], [], []
    e_ids, e_vals, e_lines = [], [], []
    fixed_ids: list[tuple[int, int]] = []
    for number, raw in enumerate(lines, start=1):
        tokens = raw.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        tag = tokens[0]
        kind = _VERTEX_TAGS.get(tag) or _EDGE_TAGS.get(tag)
        if kind is not None:
            if dim is None:
                dim = kind
            elif dim != kind:
                raise G2oParseError(f"{tag} mixes {kind}D with earlier {dim}D content", number)
        if tag in _VERTEX_TAGS:
            if len(tokens) < 2:
                raise G2oParseError(f"{tag} has no vertex id", number)
            v_ids.append(parse_vertex_id(tokens[1], number, tag))
            v_vals.append(parse_floats(tokens[2:], _POSE_FIELDS[dim], number, tag))
            v_lines.append(number)
        elif tag in _EDGE_TAGS:
            if len(tokens) < 3:
                raise G2oParseError(f"{tag} needs two vertex ids", number)
            e_ids.append((parse_vertex_id(tokens[1], number, tag),
                          parse_vertex_id(tokens[2], number, tag)))
            e_vals.append(parse_floats(tokens[3:], _POSE_FIELDS[dim] + _TRIANGLE_FIELDS[dim],
                                       number, tag))
            e_lines.append(number)
        elif tag == "FIX":
            if len(tokens) < 2:
                raise G2oParseError("FIX names no vertex", number)
            fixed_ids.extend((parse_vertex_id(t, number, tag), number) for t in tokens[1:])
        else:
            report.unknown_tags[tag] = report.unknown_tags.get(tag, 0) + 1
    if report.unknown_tags:
        LOG.warning("g2o: skipped unknown tags %s", report.unknown_tags)
    if not v_ids:
        if e_lines:
            raise G2oParseError(f"edge refers to unknown vertex {e_ids[0][0]} (the file has "
                                "no VERTEX_SE2 or VERTEX_SE3:QUAT)", e_lines[0])
        if fixed_ids:
            raise G2oParseError("FIX names a vertex that does not exist", fixed_ids[0][1])
        raise G2oParseError("no VERTEX_SE2 or VERTEX_SE3:QUAT found")
    graph = build_graph(dim, v_ids, v_vals, v_lines, e_ids, e_vals, e_lines, fixed_ids,
                        report, indefinite)
    report.vertices, report.edges = graph.num_poses, graph.num_edges
    return graph, report


def build_graph(dim: int, v_ids: list, v_vals: list, v_lines: list, e_ids: list,
                e_vals: list, e_lines: list, fixed_ids: list, report: G2oReport,
                indefinite: str) -> PoseGraph:
    graph = PoseGraph(dim)
    p = _POSE_FIELDS[dim]
    poses = np.array(v_vals, float).reshape(-1, p)
    ids = np.array(v_ids, np.int64)
    order, first = np.unique(ids, return_index=True)
    if order.shape[0] != ids.shape[0]:
        seen = np.zeros(ids.shape[0], bool)
        seen[first] = True
        dup = int(np.flatnonzero(~seen)[0])
        raise G2oParseError(f"vertex id {ids[dup]} defined twice", v_lines[dup])
    if dim == 3:
        poses[:, 3:] = _check_quaternions(poses[:, 3:], v_lines, "vertex")
    graph.add_poses(poses, ids)
    edges = np.array(e_vals, float).reshape(-1, p + _TRIANGLE_FIELDS[dim])
    ij = np.array(e_ids, np.int64).reshape(-1, 2)
    if ij.shape[0]:
        lookup = np.searchsorted(order, ij)
        lookup = np.minimum(lookup, order.shape[0] - 1)
        known = order[lookup] == ij
        if not known.all():
            row = int(np.flatnonzero(~known.all(1))[0])
            missing = ij[row][~known[row]][0]
            raise G2oParseError(f"edge refers to unknown vertex {missing}", e_lines[row])
        index_of_sorted = np.argsort(ids)  # internal index of each sorted id
        ij = index_of_sorted[lookup]
        meas = edges[:, :p]
        if dim == 3:
            meas[:, 3:] = _check_quaternions(meas[:, 3:], e_lines, "edge")
        info = upper_to_matrix(edges[:, p:], graph.tangent_size)
        info, report.indefinite_information = _handle_indefinite(info, e_lines, indefinite)
        graph.add_edges(ij[:, 0], ij[:, 1], meas, info, _edge_kinds(graph, ij),
                        check_definite=False)
    for vertex_id, number in fixed_ids:
        if not graph.has_vertex(vertex_id):
            raise G2oParseError(f"FIX names unknown vertex {vertex_id}", number)
        graph.set_fixed([graph.index_of(vertex_id)])
    return graph


def _edge_kinds(graph: PoseGraph, ij: np.ndarray) -> np.ndarray:
    """Call an edge odometry when its vertex ids are consecutive, else a loop closure."""
    ids = graph.vertex_ids
    consecutive = np.abs(ids[ij[:, 0]] - ids[ij[:, 1]]) == 1
    return np.where(consecutive, EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE).astype(np.int8)


INDEFINITE_POLICIES = ("repair", "keep", "error")


def nearest_positive_definite(info: np.ndarray, floor: float = 1e-9) -> np.ndarray:
    """Clip the eigenvalues of symmetric matrices ``(M, d, d)`` to ``floor * max eigenvalue``."""
    values, vectors = np.linalg.eigh(info)
    top = np.maximum(values[:, -1:], 0.0)
    values = np.maximum(values, floor * np.where(top > 0.0, top, 1.0))
    return (vectors * values[:, None, :]) @ np.swapaxes(vectors, 1, 2)


def _handle_indefinite(info: np.ndarray, lines: list[int], policy: str
                       ) -> tuple[np.ndarray, int]:
    """Apply the policy to information matrices that are not positive definite.

    Published files have them (cubicle.g2o: 5021 edges), and with them chi2 has no minimum.
    ``repair`` (default) replaces each with the nearest positive definite matrix (eigenvalues
    clipped); ``keep`` uses them as given, as g2o does; ``error`` refuses the file. Any of them
    is counted and warned about with the first line.
    """
    eig_min = np.linalg.eigvalsh(info)[:, 0]
    bad = np.flatnonzero(~(eig_min > 0.0))
    if not bad.size:
        return info, 0
    if policy == "error":
        raise G2oParseError("information matrix is not positive definite", lines[bad[0]])
    LOG.warning("g2o: %d edges have an information matrix that is not positive definite "
                "(first at line %d); %s", bad.size, lines[bad[0]],
                "kept as given" if policy == "keep" else "replaced by the nearest positive "
                "definite matrix")
    if policy == "repair":
        info = info.copy()
        info[bad] = nearest_positive_definite(info[bad])
    return info, int(bad.size)


def read_g2o(path: str | os.PathLike, report: G2oReport | None = None,
             indefinite: str = "repair") -> PoseGraph:
    """Read a g2o file.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    report : G2oReport, optional
        Filled with what was seen (unknown tags, counts).
    indefinite : str
        Policy for information matrices that are not positive definite (see
        :func:`parse_g2o`).

    Returns
    -------
    PoseGraph
        The graph, poses in file order, FIX vertices held fixed.

    """
    return read_parsed(path, parse_g2o, report, indefinite)


def read_parsed(path: str | os.PathLike, parse, report: G2oReport | None,  # noqa: ANN001
                *options: str, error: type[ValueError] = G2oParseError):  # noqa: ANN201
    """Read a graph file's text and ``parse(text, *options) -> (graph, report)`` it.

    The parser's report is copied into ``report`` when one is given; a file that is not text
    raises ``error`` (the format's parse error).
    """
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError as exc:
        raise error(f"{path} is not a text file: {exc}") from None
    graph, seen = parse(text, *options)
    if report is not None:
        report.__dict__.update(seen.__dict__)
    return graph


def format_g2o(graph: PoseGraph) -> str:
    """Return the g2o text of a graph (17 significant digits: values round-trip exactly)."""
    vtag = "VERTEX_SE2" if graph.dim == 2 else "VERTEX_SE3:QUAT"
    etag = "EDGE_SE2" if graph.dim == 2 else "EDGE_SE3:QUAT"
    rows, cols = np.triu_indices(graph.tangent_size)
    lines = []
    ids = graph.vertex_ids
    for vid, pose in zip(ids.tolist(), graph.poses.tolist(), strict=True):
        lines.append(" ".join([vtag, str(vid)] + [repr(v) for v in pose]))
    upper = graph.information[:, rows, cols]
    for i, j, z, inf in zip(ids[graph.edge_i].tolist(), ids[graph.edge_j].tolist(),
                            graph.measurements.tolist(), upper.tolist(), strict=True):
        lines.append(" ".join([etag, str(i), str(j)] + [repr(v) for v in z + inf]))
    fixed = ids[graph.fixed].tolist()
    if fixed:
        lines.append("FIX " + " ".join(str(v) for v in fixed))
    return "\n".join(lines) + "\n"


def write_g2o(graph: PoseGraph, path: str | os.PathLike) -> None:
    """Write a graph as g2o, atomically (see :mod:`graph_slam_backend.io.atomic_file`)."""
    atomic_write_text(path, format_g2o(graph))


__all__ = ["G2oParseError", "G2oReport", "parse_g2o", "read_g2o", "format_g2o", "write_g2o",
           "GraphError",
           # the parsing steps the other text formats share (io.toro)
           "build_graph", "parse_floats", "parse_vertex_id", "read_parsed", "upper_to_matrix",
           "value_columns"]
