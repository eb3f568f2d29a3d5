"""Saving and resuming a back-end: the g2o file, its JSON sidecar, the previous pair.

:func:`save` writes the graph as g2o and, beside it (:func:`sidecar_path`), what the g2o
format cannot hold: keyframe stamps and odometry poses, edge kinds, the fixed gauge,
counters, the latest odometry message and the motion since the last keyframe, the loop
closure stamps and the waiting closures.  The sidecar records the g2o text's SHA-256: a
g2o file and a sidecar form a *complete pair* when the hash matches.

Two slots, so that any sequence of failed, interrupted or repeated saves leaves the newest
complete save loadable:

* the current pair, ``<path>`` and ``<path>.json``;
* the previous pair, :func:`previous_path` and :func:`previous_sidecar_path`
  (``<path>.prev``, ``<path>.prev.json``).

A save first checks whether the current pair is complete; only then does it copy it to the
previous slot (hard links, each put in place with an atomic rename), and then replaces the
g2o file and the sidecar, each atomically (:mod:`graph_slam_backend.io.atomic_file`).  A
current pair that is not complete (the last save failed or was killed between its two
renames) is overwritten without touching the previous slot, which then holds the newest
complete save.  So at every instant one of the slots is a complete pair, the current one
being at least as new; :func:`read_saved` takes the newest complete pair (also across the
slots, which reads pairs from before the previous sidecar existed).  A read error while
checking aborts the save (it must not be taken for an incomplete pair).  Temporary files
that a killed save left behind are removed by :func:`remove_stray_temporaries`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from graph_slam_backend.backend.closures.book import ClosureBook
from graph_slam_backend.backend.counters import LOG, Counters
from graph_slam_backend.backend.keyframe_store import KeyframeStore
from graph_slam_backend.backend.odometry.intake import OdometryIntake
from graph_slam_backend.graph.pose_graph import PoseGraph
from graph_slam_backend.io.atomic_file import atomic_write_text, keep_previous, stray_temporaries
from graph_slam_backend.params.config import BackendConfig

__all__ = [
    "SIDECAR_FORMAT",
    "current_pair_complete",
    "file_sha256",
    "previous_path",
    "previous_sidecar_path",
    "read_saved",
    "recorded_g2o_sha256",
    "remove_stray_temporaries",
    "restore",
    "save",
    "save_slots",
    "saved_files",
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


def previous_sidecar_path(path: str | os.PathLike) -> Path:
    """Where :func:`save` keeps the previous sidecar: ``<path>.prev.json``."""
    return sidecar_path(previous_path(path))


def save_slots(path: str | os.PathLike) -> tuple[Path, Path, Path, Path]:
    """Return the four files of :func:`save` at ``path``: the current and previous pair."""
    return (Path(path), sidecar_path(path), previous_path(path), previous_sidecar_path(path))


def saved_files(path: str | os.PathLike) -> list[Path]:
    """Return the files of :func:`save` at ``path`` that exist (current and previous pair)."""
    return [p for p in save_slots(path) if p.exists()]


def remove_stray_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that interrupted saves to ``path`` left; return them.

    Only the temporaries of the four files of :func:`save` are removed (call it before
    saving, e.g. at start-up: a save in progress has its own).
    """
    stray = [tmp for p in save_slots(path) for tmp in stray_temporaries(p)]
    for tmp in stray:
        tmp.unlink(missing_ok=True)
    return stray


def file_sha256(path: Path) -> str | None:
    """Return the file's SHA-256, ``None`` if it does not exist (other read errors raise)."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except FileNotFoundError:
        return None


_SHA_FIELD = re.compile(rb'"g2o_sha256": "([0-9a-f]{64})"')


def _sidecar_state(sidecar: Path) -> dict[str, Any] | None:
    """Return the sidecar's state; ``None`` if missing, torn or foreign (read errors raise)."""
    try:
        data = sidecar.read_bytes()
    except FileNotFoundError:
        return None
    try:
        state = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(state, dict) or state.get("format") != SIDECAR_FORMAT:
        return None
    return state


def recorded_g2o_sha256(sidecar: Path) -> str | None:
    """Return the g2o hash a sidecar records (in its first 4 kB: the third field), or ``None``.

    ``None`` also for a missing file; other read errors raise.
    """
    try:
        with open(sidecar, "rb") as handle:
            head = handle.read(4096)
    except FileNotFoundError:
        return None
    match = _SHA_FIELD.search(head)
    return None if match is None else match.group(1).decode()


def current_pair_complete(path: Path) -> bool:
    """Whether ``path`` and its sidecar are a complete pair (read errors raise).

    The sidecar is whole when its hash field is read: it is replaced atomically.
    """
    recorded = recorded_g2o_sha256(sidecar_path(path))
    return recorded is not None and file_sha256(path) == recorded


def save(
    path: str | os.PathLike,
    config: BackendConfig,
    store: KeyframeStore,
    intake: OdometryIntake,
    closures: ClosureBook,
    counters: Counters,
) -> Path:
    """Write the graph as g2o at ``path`` and the resume data at :func:`sidecar_path`.

    The current pair, if complete, becomes the previous one first (see the module
    docstring).  On an error (``OSError``: a full or read-only disk) the newest complete
    save stays loadable.

    Returns
    -------
    pathlib.Path
        The sidecar path.
    """
    from graph_slam_backend.io.g2o import format_g2o

    path = Path(path)
    graph = store.flush()
    g2o_text = format_g2o(graph)
    if current_pair_complete(path):  # else the previous slot holds the newest complete save
        keep_previous(path, previous_path(path))
        keep_previous(sidecar_path(path), previous_sidecar_path(path))
    atomic_write_text(path, g2o_text)
    state = {  # the order is the format's: the hash stays within the first 4 kB
        "format": SIDECAR_FORMAT,
        "mode": config.mode,
        "g2o_sha256": hashlib.sha256(g2o_text.encode("utf-8")).hexdigest(),
        **store.state(),
        "counters": counters.values,
        **intake.state(),
        **closures.state(),
        "config": config.to_dict(),
    }
    sidecar = sidecar_path(path)
    atomic_write_text(sidecar, json.dumps(state, indent=1, allow_nan=True) + "\n")
    return sidecar


def _candidate_pairs(path: Path) -> list[tuple[Path, Path]]:
    """(g2o, sidecar) pairs, newest first: the current sidecar's, then the previous one's."""
    previous = previous_path(path)
    return [(path, sidecar_path(path)), (previous, sidecar_path(path)),
            (previous, previous_sidecar_path(path)), (path, previous_sidecar_path(path))]


def _newest_complete_pair(path: Path) -> tuple[Path, dict[str, Any]]:
    """Return the newest complete (g2o, sidecar state) pair of :func:`save` at ``path``.

    Raises
    ------
    ValueError
        No complete pair (the message says what was found).
    """
    states: dict[Path, dict[str, Any] | None] = {}
    hashes: dict[Path, str | None] = {}
    for g2o, sidecar in _candidate_pairs(path):
        if sidecar not in states:
            states[sidecar] = _sidecar_state(sidecar)
        state = states[sidecar]
        if state is None:
            continue
        if g2o not in hashes:
            hashes[g2o] = file_sha256(g2o)
        if hashes[g2o] == state.get("g2o_sha256"):
            if g2o != path or sidecar != sidecar_path(path):
                LOG.warning("%s: the last save did not complete; resuming from the newest "
                            "complete one (%s, %s)", path, g2o, sidecar)
            return g2o, state
    sidecar = sidecar_path(path)
    if not sidecar.exists() and not previous_sidecar_path(path).exists():
        raise ValueError(f"cannot read resume data {sidecar}: no such file")
    if all(state is None for state in states.values()):
        raise ValueError(f"{sidecar}: not a {SIDECAR_FORMAT} file")
    raise ValueError(f"{path} does not match {sidecar} (interrupted or foreign save, and "
                     "no complete previous save)")


def read_saved(
    path: str | os.PathLike, config: BackendConfig
) -> tuple[PoseGraph, np.ndarray, dict[str, Any]]:
    """Read the newest complete saved pair: the graph, the keyframe stamps, the sidecar state.

    Falls back to the previous pair when the last save did not complete (logged).

    Raises
    ------
    ValueError
        Missing/foreign sidecar, mode mismatch, or no g2o file that matches a sidecar.
    """
    from graph_slam_backend.io.g2o import read_g2o

    g2o, state = _newest_complete_pair(Path(path))
    if state["mode"] != config.mode:
        raise ValueError(
            f"{sidecar_path(path)}: saved in mode {state['mode']!r}, config is {config.mode!r}"
        )
    graph = read_g2o(g2o)
    stamps = np.asarray(state["keyframe_stamps"], dtype=np.int64)
    if graph.dim != config.dim or graph.num_poses != stamps.shape[0]:
        raise ValueError(f"{g2o}: graph does not match the resume data")
    return graph, stamps, state


def restore(
    graph: PoseGraph,
    state: dict[str, Any],
    store: KeyframeStore,
    intake: OdometryIntake,
    closures: ClosureBook,
    counters: Counters,
) -> None:
    """Put what :func:`read_saved` returned into a fresh back-end's parts.

    Each part takes its own share back (``restore``), the store first: the intake resumes
    on its keyframes.
    """
    store.restore(graph, state)
    counters.restore(state["counters"])
    closures.restore(state)
    intake.restore(state)
