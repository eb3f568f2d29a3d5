"""Where ``~/reset`` keeps the map it clears: archives beside the save path, the newest kept.

Before a reset clears the graph, the map is saved
(:func:`~graph_slam_backend.backend.persistence.save`) to an archive beside the node's save
path ``<folder>/<stem><suffix>`` (``map.g2o``): ``<folder>/<stem>.<UTC time><suffix>``, the
time as ``YYYY-MM-DDTHH-MM-SS`` (``map.2026-12-25T02-01-00.g2o``; a second archive within the
same second gets ``-2``, ``-3``, ...), with its resume data ``<archive>.json`` beside it.  No
save to the save path touches an archive: its names are not among the four files of a save
(:func:`~graph_slam_backend.backend.persistence.save_slots`).  An archive is a save like any
other: a node started with ``graph_file`` set to it resumes from it, and ``optimize`` reads
its g2o file.

:func:`prune` keeps the newest ``keep`` archives of a save path and removes older ones, but
only an archive that is exactly what an archive save wrote: a complete pair of this
back-end's (:mod:`~graph_slam_backend.backend.save_ownership`) with no previous pair (a node
that resumed from an archive and saved to it has made it a map in use: it is kept, and so
is anything else that merely has an archive's name).
"""

from __future__ import annotations

import os
import re
from datetime import UTC, datetime
from pathlib import Path

from graph_slam_backend.backend.persistence import (
    current_pair_complete,
    previous_path,
    previous_sidecar_path,
    save_slots,
    sidecar_path,
)
from graph_slam_backend.backend.save_ownership import foreign_files

__all__ = ["TIME_FORMAT", "archive_path", "archives", "prune"]

#: The UTC time in an archive's name (``datetime.strftime``; no ``:``, which some file
#: systems and tools refuse).
TIME_FORMAT = "%Y-%m-%dT%H-%M-%S"
_TIME = r"\d{4}-\d{2}-\d{2}T\d{2}-\d{2}-\d{2}"


def _stem_suffix(path: Path) -> tuple[str, str]:
    """``map.g2o`` -> ``("map", ".g2o")``; a name without a suffix keeps it empty."""
    return path.stem, path.suffix


def _pattern(path: Path) -> re.Pattern[str]:
    stem, suffix = _stem_suffix(path)
    return re.compile(rf"{re.escape(stem)}\.({_TIME})(?:-(\d+))?{re.escape(suffix)}")


def archive_path(path: str | os.PathLike, when: datetime | None = None) -> Path:
    """Return a new archive name for the save path ``path`` at ``when`` (UTC; default now).

    None of the four save files at the returned path exists (a name taken within the same
    second gets the next ``-<n>``).
    """
    path = Path(path)
    when = datetime.now(UTC) if when is None else when.astimezone(UTC)
    stem, suffix = _stem_suffix(path)
    base = f"{stem}.{when.strftime(TIME_FORMAT)}"
    for n in range(1, 10_000):
        name = f"{base}{suffix}" if n == 1 else f"{base}-{n}{suffix}"
        candidate = path.with_name(name)
        if not any(p.exists() or p.is_symlink() for p in save_slots(candidate)):
            return candidate
    raise FileExistsError(f"{path.parent}: no free archive name for {base}")  # pragma: no cover


def archives(path: str | os.PathLike) -> list[Path]:
    """Return the archives of the save path ``path`` that exist, oldest first (by name)."""
    path = Path(path)
    pattern = _pattern(path)
    try:
        names = os.listdir(path.parent)
    except FileNotFoundError:
        return []
    found = []
    for name in names:
        match = pattern.fullmatch(name)
        if match is not None:
            found.append((match.group(1), int(match.group(2) or 1), path.parent / name))
    return [archive for _, _, archive in sorted(found)]


def _removable(archive: Path) -> bool:
    """Whether ``archive`` is exactly an archive save's pair (see the module docstring)."""
    if previous_path(archive).exists() or previous_sidecar_path(archive).exists():
        return False
    return current_pair_complete(archive) and not foreign_files(archive)


def prune(path: str | os.PathLike, keep: int) -> tuple[list[Path], list[Path]]:
    """Keep the newest ``keep`` archives of ``path``; remove the older ones that may go.

    Returns
    -------
    (removed, kept)
        The older archives removed (g2o file and resume data), and those kept because they
        are not exactly an archive save's pair (see the module docstring).  Read and remove
        errors raise (an archive then stays whole, or keeps only its g2o file, which
        ``optimize`` still reads).
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1 (got {keep})")
    removed, kept = [], []
    for archive in archives(path)[:-keep]:
        if not _removable(archive):
            kept.append(archive)
            continue
        sidecar_path(archive).unlink()
        archive.unlink()
        removed.append(archive)
    return removed, kept
