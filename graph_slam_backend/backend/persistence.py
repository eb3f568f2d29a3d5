"""Saving and resuming a back-end: the g2o file, its JSON sidecar, the previous pair.

:func:`save` writes the graph as g2o and, beside it (:func:`sidecar_path`), what the g2o
format cannot hold: keyframe stamps and odometry poses, edge kinds, the fixed gauge,
counters, the latest odometry message and the motion since the last keyframe, the loop
closure stamps and the waiting closures.  Both files are written atomically
(:mod:`graph_slam_backend.io.atomic_file`), the g2o file first; the sidecar records the g2o
file's SHA-256, and the g2o file being replaced is kept as :func:`previous_path`, so that
:func:`read_saved` can tell a pair that does not belong together and fall back to the
previous complete one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from graph_slam_backend.backend.closures import ClosureBook, PendingClosure
from graph_slam_backend.backend.config import BackendConfig
from graph_slam_backend.backend.counters import LOG, Counters
from graph_slam_backend.backend.intake import OdometryIntake
from graph_slam_backend.backend.keyframe_store import KeyframeStore
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.io.atomic_file import atomic_write_text, keep_previous

__all__ = [
    "SIDECAR_FORMAT",
    "previous_path",
    "read_saved",
    "restore",
    "save",
    "sidecar_path",
]

#: Format tag of the sidecar (the facade's module name: files saved before the split load).
SIDECAR_FORMAT = "graph_slam_backend.backend.facade/1"


def sidecar_path(path: str | os.PathLike) -> Path:
    """Where :func:`save` puts the resume data next to the g2o file: ``<path>.json``."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def previous_path(path: str | os.PathLike) -> Path:
    """Where :func:`save` keeps the previous g2o file: ``<path>.prev``."""
    path = Path(path)
    return path.with_name(path.name + ".prev")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _last_odometry(intake: OdometryIntake) -> dict[str, Any] | None:
    if intake.last_stamp is None:
        return None
    block = intake.last_cov_block
    return {
        "stamp_ns": intake.last_stamp,
        "pose": intake.last_pose.tolist(),
        "covariance_block": None if block is None else block.tolist(),
    }


def _pending_to_json(c: PendingClosure) -> dict[str, Any]:
    return {
        "stamp_i": c.stamp_i, "stamp_j": c.stamp_j,
        "measurement": c.measurement.tolist(), "cov_body": c.cov_body.tolist(),
        "defaulted": c.defaulted,
    }


def _pending_from_json(c: dict[str, Any]) -> PendingClosure:
    return PendingClosure(
        int(c["stamp_i"]), int(c["stamp_j"]), np.asarray(c["measurement"], dtype=float),
        np.asarray(c["cov_body"], dtype=float), bool(c["defaulted"]),
    )


def save(
    path: str | os.PathLike,
    config: BackendConfig,
    store: KeyframeStore,
    intake: OdometryIntake,
    closures: ClosureBook,
    counters: Counters,
) -> Path:
    """Write the graph as g2o at ``path`` and the resume data at :func:`sidecar_path`.

    Returns
    -------
    pathlib.Path
        The sidecar path.
    """
    from graph_slam_backend.io.g2o import write_g2o

    path = Path(path)
    graph = store.flush()
    keep_previous(path, previous_path(path))
    write_g2o(graph, path)
    state = {
        "format": SIDECAR_FORMAT,
        "mode": config.mode,
        "g2o_sha256": _sha256(path),
        "keyframe_stamps": [int(t) for t in store.stamps.view()],
        "keyframe_odometry": store.odometry.view().tolist(),
        "edge_kinds": graph.edge_kind.astype(int).tolist(),
        "fixed": np.flatnonzero(graph.fixed).tolist(),
        "counters": counters.values,
        "last_odometry": _last_odometry(intake),
        "relative_since_keyframe": np.asarray(intake.rel).tolist(),
        "interval": intake.interval.state(),
        "closure_stamps": [
            [edge, ti, tj] for edge, (ti, tj) in sorted(closures.edge_stamps.items())
        ],
        "unverified_closures": sorted(closures.unverified),
        "pending_closures": [_pending_to_json(c) for c in closures.queue],
        "config": config.to_dict(),
    }
    sidecar = sidecar_path(path)
    atomic_write_text(sidecar, json.dumps(state, indent=1, allow_nan=True) + "\n")
    return sidecar


def read_saved(
    path: str | os.PathLike, config: BackendConfig
) -> tuple[PoseGraph, np.ndarray, dict[str, Any]]:
    """Read a saved pair: the graph, the keyframe stamps and the sidecar state.

    Falls back to :func:`previous_path` when the last save was interrupted between its two
    renames (logged).

    Raises
    ------
    ValueError
        Missing/foreign sidecar, mode mismatch, or a g2o file that does not match it.
    """
    from graph_slam_backend.io.g2o import read_g2o

    path = Path(path)
    sidecar = sidecar_path(path)
    try:
        state = json.loads(sidecar.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read resume data {sidecar}: {exc}") from exc
    if state.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{sidecar}: not a {SIDECAR_FORMAT} file")
    if state["mode"] != config.mode:
        raise ValueError(
            f"{sidecar}: saved in mode {state['mode']!r}, config is {config.mode!r}"
        )
    if _sha256(path) != state["g2o_sha256"]:
        previous = previous_path(path)
        if not (previous.exists() and _sha256(previous) == state["g2o_sha256"]):
            raise ValueError(f"{path} does not match {sidecar} (interrupted or foreign save)")
        LOG.warning("%s: the last save was interrupted; resuming from the previous one (%s)",
                    path, previous)
        path = previous
    graph = read_g2o(path)
    stamps = np.asarray(state["keyframe_stamps"], dtype=np.int64)
    if graph.dim != config.dim or graph.num_poses != stamps.shape[0]:
        raise ValueError(f"{path}: graph does not match the resume data")
    return graph, stamps, state


def _rebuilt_graph(graph: PoseGraph, state: dict[str, Any]) -> PoseGraph:
    """Rebuild the g2o graph with the edge kinds and the gauge of the sidecar.

    The g2o file does not say which edges are closures or which poses are fixed.
    """
    kinds = np.asarray(state["edge_kinds"], dtype=np.int8)
    if kinds.shape != (graph.num_edges,):
        raise ValueError("resume data: edge kinds do not match the graph")
    fixed = np.zeros(graph.num_poses, dtype=bool)
    fixed[np.asarray(state["fixed"], dtype=np.int64)] = True
    rebuilt = PoseGraph(graph.dim)
    rebuilt.add_poses(graph.poses, fixed=fixed)
    rebuilt.add_edges(graph.edge_i, graph.edge_j, graph.measurements, graph.information,
                      kinds, check_definite=False)
    return rebuilt


def restore(
    graph: PoseGraph,
    stamps: np.ndarray,
    state: dict[str, Any],
    store: KeyframeStore,
    intake: OdometryIntake,
    closures: ClosureBook,
    counters: Counters,
) -> None:
    """Put what :func:`read_saved` returned into a fresh back-end's parts."""
    store.restore(
        _rebuilt_graph(graph, state), stamps,
        np.asarray(state["keyframe_odometry"], dtype=float),
    )
    counters.restore(state["counters"])
    closures.edge_stamps = {
        int(e): (int(ti), int(tj)) for e, ti, tj in state.get("closure_stamps", [])
    }
    closures.keys = set(closures.edge_stamps.values())
    closures.unverified = {int(e) for e in state.get("unverified_closures", [])}
    for c in state["pending_closures"]:
        pending = _pending_from_json(c)
        closures.queue.append(pending)
        closures.keys.add((pending.stamp_i, pending.stamp_j))
    last = state["last_odometry"]
    if last is not None and stamps.size:
        intake.resume(last, state["relative_since_keyframe"], state["interval"])
