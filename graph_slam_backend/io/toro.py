"""Reading and writing TORO ``.graph`` files (2D and 3D pose graphs).

What is read and written, field for field (``R(a)`` is the 2D rotation by ``a``):

* ``VERTEX2 id x y theta`` (read and written; ``VERTEX`` is read as the same, TORO's own
  writer uses it): a pose ``(x, y, theta)``, theta in radians.
* ``EDGE2 id1 id2 x y theta xx xy yy tt xt yt`` (read and written; ``EDGE`` is read as the
  same): the measurement ``Z`` of ``X_id1^-1 X_id2`` and its information over
  ``(x, y, theta)``, stored as the six entries ``xx xy yy tt xt yt`` of the symmetric 3x3
  matrix ``S``.  TORO's error is ``r = p(X_1 Z) - p(X_2)`` in the world frame weighted by
  ``R(theta_1) S R(theta_1)^T``, i.e. ``S`` is the information of the translation error
  in the frame of ``X_1``.  Our (g2o's ``EDGE_SE2``) error ``t2v(Z^-1 X_1^-1 X_2)`` is that
  error rotated by ``R(-theta_Z)`` (exactly, not only to first order), so the information
  read is ``Omega = T S T^T`` with ``T = diag(R(-theta_Z), 1)`` and written back as
  ``S = T^T Omega T`` (``frame="toro"``, the default).  ``frame="gtsam"`` takes ``S`` as
  ``Omega`` unrotated, as GTSAM's ``load2D(..., NoiseFormatTORO)`` does.
* ``VERTEX3 id x y z roll pitch yaw`` (read and written): a pose, rotation
  ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (radians, about the fixed axes x, then y, then z),
  stored here as a unit quaternion.
* ``EDGE3 id1 id2 x y z roll pitch yaw`` followed by the 21 upper-triangular entries of
  the 6x6 information, row by row, over ``(roll, pitch, yaw, x, y, z)``: rotation first,
  as TORO's pose vector and GTSAM's ``Pose3`` tangent are.  It is taken, as GTSAM takes
  it, as the information of the error ``Z^-1 X_1^-1 X_2`` (rotation vector, translation;
  rotation and translation blocks swapped to our order, translation first).  g2o's
  ``EDGE_SE3:QUAT`` error uses the quaternion vector part, half the rotation vector, so the
  rotation rows and columns are scaled by 2 (``Omega = J^-1 M J^-1``, ``J`` the diagonal of
  :data:`graph_slam_backend.noise.charts.J_DIAG`), and by 1/2 on writing.  A line with
  no information (8 numbers after the tag, as in ``sphere_smallnoise.graph``) gets TORO's
  default, the identity ``M``.  TORO's optimizer uses only the smallest diagonal entry of
  each 3x3 block, so for isotropic blocks (the published files) every frame is the same.
  Always written with the 21 entries.

Lines whose first word is none of these (``EQUIV``, ``FIX``, comments, ...) are skipped,
counted in :attr:`~graph_slam_backend.io.g2o.G2oReport.unknown_tags` and warned about.
``EQUIV id1 id2`` (TORO merges the two vertices) is skipped as GTSAM skips it.  GTSAM's
landmark lines (``BR``, ``LANDMARK``, ``VERTEX_XY``) are read and written by
:mod:`graph_slam_backend.io.toro_landmarks` into a factor graph.  A file
holds 2D or 3D tags, not both.  Fixed poses cannot be written (the format has no such
line; a warning says so).  Malformed lines raise :class:`ToroParseError` naming the line.

Sources checked (read, not copied): OpenSLAM-org/openslam_toro (``posegraph2.cpp``
``TreePoseGraph2::load``: tag and field order, information order ``xx xy yy tt xt yt``;
``treeoptimizer2.cpp`` ``TreeOptimizer2::error``: the world-frame residual weighted by
``R_1 S R_1^T``; ``posegraph3.cpp`` ``TreePoseGraph3::load``: ``VERTEX3``/``EDGE3`` field
order, 21 entries row by row, identity when absent, ``EQUIV`` collapses an edge;
``transformation3.hh``/``.hxx``: pose vector ``(roll, pitch, yaw, x, y, z)``, rotation
``Rz(yaw) Ry(pitch) Rx(roll)``).  borglab/gtsam ``gtsam/slam/dataset.cpp`` at 0ffe6c9
(``parseVertexPose``/``parseEdge``: same 2D fields; ``createNoiseModel``: TORO order taken
as information without any rotation, or, the default ``NoiseFormatAUTO`` on
``xx 0 yy tt 0 0``, as a *covariance*; ``readG2o`` reads ``EDGE2`` in g2o's order, so it
refuses a TORO line whose ``yt`` is 0 and misreads the others; ``operator>>(Rot3)``:
``roll pitch yaw`` into ``Rot3::Ypr``; the ``EDGE3`` parser reads the 21 entries from the
file stream, so a line without them takes the next line's words and GTSAM stops reading
the file after it).  MATLAB's ``tororead`` could not be found in any source available
here.  SE-Sync's ``CSAIL.g2o`` (converted from ``CSAIL_P_toro.graph``) equals ``T S T^T``
to 8e-10 relative; the README's "TORO files" gives the rest of the evidence for the frame.
"""

from __future__ import annotations

import logging
import os

import numpy as np

from graph_slam_backend.geometry import se3
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.io.atomic_file import atomic_write_text
from graph_slam_backend.io.g2o import (
    G2oParseError,
    G2oReport,
    build_graph,
    parse_floats,
    parse_vertex_id,
    read_parsed,
    value_columns,
)
from graph_slam_backend.noise.charts import J_DIAG

LOG = logging.getLogger(__name__)

#: Information frames of ``EDGE2`` (see the module docstring).
FRAMES = ("toro", "gtsam")
#: Tag -> (dimension, vertex or edge).
_TAGS = {"VERTEX2": (2, "vertex"), "VERTEX": (2, "vertex"), "EDGE2": (2, "edge"),
         "EDGE": (2, "edge"), "VERTEX3": (3, "vertex"), "EDGE3": (3, "edge")}
#: Numbers after the ids: (pose fields, information fields).
_FIELDS = {2: (3, 6), 3: (6, 21)}
#: TORO's 3D order (rotation, translation) <-> ours (translation, rotation); its own inverse.
_SWAP = np.array([3, 4, 5, 0, 1, 2])
_UPPER3 = np.triu_indices(3)
_UPPER6 = np.triu_indices(6)
#: Where ``xx xy yy tt xt yt`` go in the 3x3 matrix over (x, y, theta).
_TORO2_ROWS = np.array([0, 0, 1, 2, 0, 1])
_TORO2_COLS = np.array([0, 1, 1, 2, 2, 2])


class ToroParseError(G2oParseError):
    """A TORO file that cannot be read; ``line_number`` is 1-based (0 when not line-bound)."""


def _as_toro(exc: G2oParseError) -> ToroParseError:
    error = ToroParseError("")
    error.args, error.line_number = exc.args, exc.line_number
    return error


# ----------------------------------------------------------------- information
def _edge_frame(theta: np.ndarray) -> np.ndarray:
    """``T = diag(R(-theta), 1)``, shape ``(M, 3, 3)``."""
    c, s = np.cos(theta), np.sin(theta)
    t = np.zeros((theta.shape[0], 3, 3))
    t[:, 0, 0], t[:, 0, 1], t[:, 1, 0], t[:, 1, 1], t[:, 2, 2] = c, s, -s, c, 1.0
    return t


def information_from_toro_2d(values: np.ndarray, theta: np.ndarray,
                             frame: str = "toro") -> np.ndarray:
    """``EDGE2``'s ``xx xy yy tt xt yt`` ``(M, 6)`` -> our information ``(M, 3, 3)``."""
    values = np.asarray(values, float).reshape(-1, 6)
    s = np.zeros((values.shape[0], 3, 3))
    s[:, _TORO2_ROWS, _TORO2_COLS] = values
    s[:, _TORO2_COLS, _TORO2_ROWS] = values
    if frame == "gtsam":
        return s
    t = _edge_frame(np.asarray(theta, float).reshape(-1))
    return t @ s @ np.swapaxes(t, 1, 2)


def information_to_toro_2d(info: np.ndarray, theta: np.ndarray,
                           frame: str = "toro") -> np.ndarray:
    """Inverse of :func:`information_from_toro_2d`: ``(M, 3, 3)`` -> ``(M, 6)``."""
    s = np.asarray(info, float).reshape(-1, 3, 3)
    if frame != "gtsam":
        t = _edge_frame(np.asarray(theta, float).reshape(-1))
        s = np.swapaxes(t, 1, 2) @ s @ t
    return 0.5 * (s[:, _TORO2_ROWS, _TORO2_COLS] + s[:, _TORO2_COLS, _TORO2_ROWS])


def information_from_toro_3d(values: np.ndarray) -> np.ndarray:
    """``EDGE3``'s 21 entries ``(M, 21)`` -> our information ``(M, 6, 6)`` (see the docstring)."""
    values = np.asarray(values, float).reshape(-1, 21)
    m = np.zeros((values.shape[0], 6, 6))
    m[:, _UPPER6[0], _UPPER6[1]] = values
    m[:, _UPPER6[1], _UPPER6[0]] = values
    m = m[:, _SWAP][:, :, _SWAP]
    return m / (J_DIAG[:, None] * J_DIAG[None, :])


def information_to_toro_3d(info: np.ndarray) -> np.ndarray:
    """Inverse of :func:`information_from_toro_3d`: ``(M, 6, 6)`` -> ``(M, 21)``."""
    m = np.asarray(info, float).reshape(-1, 6, 6) * (J_DIAG[:, None] * J_DIAG[None, :])
    m = m[:, _SWAP][:, :, _SWAP]
    m = 0.5 * (m + np.swapaxes(m, 1, 2))
    return m[:, _UPPER6[0], _UPPER6[1]]


# ----------------------------------------------------------------- parsing
def _tag_of(line: str) -> str:
    head = line.split(None, 1)
    return head[0] if head else ""


def _rows_line_by_line(lines: list[str], numbers: np.ndarray, tag: str, num_ids: int,
                       widths: tuple[int, ...]) -> tuple[np.ndarray, list[list[float]]]:
    """Parse rows one at a time; the first bad one raises, naming its line."""
    ids, values = [], []
    for k in numbers.tolist():
        tokens = lines[k].split()
        number = k + 1
        if len(tokens) < 1 + num_ids:
            raise ToroParseError(f"{tag} needs {num_ids} vertex id{'s' * (num_ids > 1)}",
                                 number)
        rest = tokens[1 + num_ids:]
        if len(rest) not in widths:
            raise ToroParseError(f"{tag} needs {' or '.join(map(str, widths))} numbers after "
                                 f"the vertex ids, got {len(rest)}", number)
        try:
            ids.append([parse_vertex_id(t, number, tag) for t in tokens[1:1 + num_ids]])
            values.append(parse_floats(rest, len(rest), number, tag))
        except G2oParseError as exc:
            raise _as_toro(exc) from None
    return np.array(ids, np.int64).reshape(-1, num_ids), values


def _read_rows(lines: list[str], numbers: np.ndarray, tag: str, num_ids: int,
               widths: tuple[int, ...]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Return ``(ids, values, line_numbers)`` per width for the rows of one tag.

    Column by column (:func:`graph_slam_backend.io.g2o.value_columns`) when every row has the
    same width; otherwise line by line, which names the first bad line.
    """
    rows = [lines[k] for k in numbers.tolist()]
    for width in widths:
        table = value_columns(rows, tag, num_ids, width)
        if table is not None:
            return [(table[0], table[1], numbers + 1)]
    ids, values = _rows_line_by_line(lines, numbers, tag, num_ids, widths)
    sizes = np.array([len(v) for v in values])
    out = []
    for width in widths:
        sel = np.flatnonzero(sizes == width)
        if sel.size:
            out.append((ids[sel], np.array([values[k] for k in sel.tolist()], float),
                        numbers[sel] + 1))
    return out


def _dimension(tags: list[str]) -> int:
    dims = [(_TAGS[t][0], k) for k, t in enumerate(tags) if t in _TAGS]
    if not dims:
        raise ToroParseError("no VERTEX2, EDGE2, VERTEX3 or EDGE3 line found")
    first = dims[0][0]
    other = next((k for d, k in dims if d != first), None)
    if other is not None:
        raise ToroParseError(f"{tags[other]} mixes {5 - first}D with earlier {first}D content",
                             other + 1)
    return first


def parse_toro(text: str, frame: str = "toro", indefinite: str = "repair"
               ) -> tuple[PoseGraph, G2oReport]:
    """Parse TORO text into a :class:`PoseGraph` (see the module docstring for the fields).

    ``frame``: how ``EDGE2`` information is read (``"toro"``, default, or ``"gtsam"``);
    ``indefinite``: as in :func:`graph_slam_backend.io.g2o.parse_g2o`.

    Raises
    ------
    ToroParseError
        On a malformed line, mixed 2D/3D content, a duplicate or unknown vertex, or an
        information matrix that is not positive definite (``indefinite="error"``).

    """
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    lines = text.splitlines()
    tags = [_tag_of(line) for line in lines]
    dim = _dimension(tags)
    report = G2oReport()
    tag_array = np.array(tags, dtype=object)
    for tag, count in zip(*np.unique(tag_array[tag_array != ""], return_counts=True),
                          strict=True):
        if tag not in _TAGS and not tag.startswith("#"):
            report.unknown_tags[str(tag)] = int(count)
    if report.unknown_tags:
        LOG.warning("toro: skipped tags %s%s", report.unknown_tags,
                    " (EQUIV: TORO merges the two vertices; GTSAM and this reader skip it)"
                    if "EQUIV" in report.unknown_tags else "")
    pose_fields, info_fields = _FIELDS[dim]
    v_parts, e_parts = [], []
    for tag, (tag_dim, kind) in _TAGS.items():
        numbers = np.flatnonzero(tag_array == tag)
        if tag_dim != dim or not numbers.size:
            continue
        if kind == "vertex":
            v_parts += _read_rows(lines, numbers, tag, 1, (pose_fields,))
        else:
            widths = (pose_fields + info_fields,) + ((pose_fields,) if dim == 3 else ())
            e_parts += _read_rows(lines, numbers, tag, 2, widths)
    if not v_parts:
        line = int(e_parts[0][2][0])
        raise ToroParseError(f"edge refers to unknown vertex {e_parts[0][0][0, 0]} (the file "
                             "has no vertex lines)", line)
    v_ids, v_vals, v_lines = _merge(v_parts, 1, pose_fields)
    e_ids, e_vals, e_lines = _merge(e_parts, 2, pose_fields + info_fields, dim)
    order = np.argsort(v_lines, kind="stable")
    e_order = np.argsort(e_lines, kind="stable")
    poses, meas, info = _to_graph_values(dim, v_vals[order], e_vals[e_order], frame)
    rows, cols = np.triu_indices(3 if dim == 2 else 6)
    try:
        graph = build_graph(dim, v_ids[order, 0], poses, v_lines[order].tolist(),
                            e_ids[e_order], np.hstack([meas, info[:, rows, cols]]),
                            e_lines[e_order].tolist(), [], report, indefinite)
    except G2oParseError as exc:
        raise _as_toro(exc) from None
    report.vertices, report.edges = graph.num_poses, graph.num_edges
    return graph, report


def _merge(parts: list, num_ids: int, width: int, dim: int = 2
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack the parts of every tag; 3D edges without information get TORO's identity."""
    identity = np.eye(6)[_UPPER6]
    ids, values, numbers = [], [], []
    for part_ids, part_values, part_lines in parts:
        if part_values.shape[1] < width:  # EDGE3 without information
            part_values = np.hstack([part_values, np.tile(identity, (part_values.shape[0], 1))])
        ids.append(part_ids)
        values.append(part_values)
        numbers.append(part_lines)
    if not ids:
        return np.zeros((0, num_ids), np.int64), np.zeros((0, width)), np.zeros(0, np.int64)
    return np.vstack(ids), np.vstack(values), np.concatenate(numbers)


def _to_graph_values(dim: int, vertices: np.ndarray, edges: np.ndarray, frame: str
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TORO values -> our poses, measurements and information matrices."""
    if dim == 2:
        return vertices, edges[:, :3], information_from_toro_2d(edges[:, 3:], edges[:, 2], frame)
    poses = np.hstack([vertices[:, :3], se3.quat_from_rpy(vertices[:, 3:6])])
    meas = np.hstack([edges[:, :3], se3.quat_from_rpy(edges[:, 3:6])])
    return poses, meas, information_from_toro_3d(edges[:, 6:])


def read_toro(path: str | os.PathLike, report: G2oReport | None = None, frame: str = "toro",
              indefinite: str = "repair") -> PoseGraph:
    """Read a TORO ``.graph`` file (see :func:`parse_toro`); ``report`` is filled if given."""
    return read_parsed(path, parse_toro, report, frame, indefinite, error=ToroParseError)


# ----------------------------------------------------------------- writing
def format_toro(graph: PoseGraph, frame: str = "toro") -> str:
    """Return the TORO text of a graph (17 significant digits)."""
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if graph.fixed.any():
        LOG.warning("toro: %d fixed poses are written as free poses (TORO files have no "
                    "fixed poses)", int(graph.fixed.sum()))
    ids = graph.vertex_ids
    meas = graph.measurements
    if graph.dim == 2:
        vtag, etag = "VERTEX2", "EDGE2"
        poses, z = graph.poses, meas
        info = information_to_toro_2d(graph.information, meas[:, 2], frame)
    else:
        vtag, etag = "VERTEX3", "EDGE3"
        poses = np.hstack([graph.poses[:, :3], se3.rpy_from_quat(graph.poses[:, 3:])])
        z = np.hstack([meas[:, :3], se3.rpy_from_quat(meas[:, 3:])])
        info = information_to_toro_3d(graph.information)
    lines = [" ".join([vtag, str(vid)] + [repr(v) for v in pose])
             for vid, pose in zip(ids.tolist(), poses.tolist(), strict=True)]
    lines += [" ".join([etag, str(i), str(j)] + [repr(v) for v in values + inf])
              for i, j, values, inf in zip(ids[graph.edge_i].tolist(),
                                           ids[graph.edge_j].tolist(), z.tolist(),
                                           info.tolist(), strict=True)]
    return "\n".join(lines) + "\n"


def write_toro(graph: PoseGraph, path: str | os.PathLike, frame: str = "toro") -> None:
    """Write a graph as TORO, atomically (see :mod:`graph_slam_backend.io.atomic_file`)."""
    atomic_write_text(path, format_toro(graph, frame))


__all__ = ["FRAMES", "ToroParseError", "format_toro", "information_from_toro_2d",
           "information_from_toro_3d", "information_to_toro_2d", "information_to_toro_3d",
           "parse_toro", "read_toro", "write_toro"]
