"""Whether the files at a save path are saves of this back-end: another's file is never replaced.

:func:`~graph_slam_backend.backend.persistence.save` writes four files at a path, the current
and the previous pair (:func:`~graph_slam_backend.backend.persistence.save_slots`).  Before a
save replaces any of them, every one that exists must be a save of this back-end
(:func:`foreign_files`):

* a resume-data slot (``<path>.json``, ``<path>.prev.json``): a regular file that opens as
  a JSON object whose first field is the format tag
  (:data:`~graph_slam_backend.backend.persistence.SIDECAR_FORMAT`) and that records a g2o
  hash (``json.dumps`` of :func:`~graph_slam_backend.backend.persistence.save` writes both in
  its first lines);
* a g2o slot (``<path>``, ``<path>.prev``): a regular file whose SHA-256 one of the two
  resume-data files records (a complete pair), or one the caller vouches for (``known``:
  what it wrote itself, what it accepted at start-up, :func:`interrupted_save_g2o`).

Anything else (a text file of user data, another program's g2o or JSON file, a folder) is
foreign, and the caller must not save there.  The check reads a few kB of each resume-data
file and hashes the g2o files (milliseconds for a large map).  It cannot see a file put in
place between the check and the save's rename; the node checks before every save.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from pathlib import Path

from graph_slam_backend.backend.persistence import (
    SIDECAR_FORMAT,
    file_sha256,
    recorded_g2o_sha256,
    save_slots,
    sidecar_path,
)

__all__ = ["foreign_files", "interrupted_save_g2o", "vouched_hashes"]

#: How the resume data written by ``persistence.save`` starts (``json.dumps(indent=1)``).
_SIDECAR_HEAD = b'{\n "format": "' + SIDECAR_FORMAT.encode() + b'"'


def _is_our_sidecar(sidecar: Path) -> bool:
    """Whether an existing file is resume data of ours: the format tag first, a g2o hash."""
    if not sidecar.is_file():
        return False
    with open(sidecar, "rb") as handle:
        head = handle.read(len(_SIDECAR_HEAD))
    return head == _SIDECAR_HEAD and recorded_g2o_sha256(sidecar) is not None


def foreign_files(path: str | os.PathLike, known: Collection[str] = ()) -> list[str]:
    """Return why each existing file of the four save slots at ``path`` is not ours.

    Parameters
    ----------
    path
        Where the save goes (the g2o file).
    known
        SHA-256 hashes of g2o files the caller vouches for (see the module docstring).

    Returns
    -------
    list of str
        One ``"<file>: <why>"`` per foreign file; empty when every existing file is a save
        of this back-end (or none exists).  Read errors (other than a missing file) raise.
    """
    g2o, sidecar, previous, previous_sidecar = save_slots(path)
    out, recorded = [], set()
    for data in (sidecar, previous_sidecar):
        if not data.exists() and not data.is_symlink():
            continue
        if _is_our_sidecar(data):
            recorded.add(recorded_g2o_sha256(data))
        else:
            out.append(f"{data}: not resume data of graph_slam_backend "
                       f"(no {SIDECAR_FORMAT!r} JSON object)")
    for graph in (g2o, previous):
        if not graph.exists() and not graph.is_symlink():
            continue
        if not graph.is_file():
            out.append(f"{graph}: not a regular file")
            continue
        digest = file_sha256(graph)
        if digest not in recorded and digest not in known:
            out.append(f"{graph}: not a g2o file this back-end saved (its SHA-256 is not in "
                       f"the resume data {sidecar_path(path).name} or "
                       f"{sidecar_path(previous).name} beside it)")
    return out


def vouched_hashes(path: str | os.PathLike) -> set[str]:
    """Return the SHA-256 of the g2o files at ``path`` (current and previous) that exist.

    A caller that has just saved to ``path`` (or checked it) vouches for them.
    """
    g2o, _, previous, _ = save_slots(path)
    return {digest for digest in map(file_sha256, (g2o, previous)) if digest is not None}


def interrupted_save_g2o(path: str | os.PathLike, dim: int) -> str | None:
    """Return the SHA-256 of the g2o file at ``path`` if it is an interrupted save's.

    A save killed between its two renames leaves its new g2o file beside the previous
    resume data, which does not record its hash, and
    :func:`~graph_slam_backend.backend.persistence.read_saved` then resumes from the
    previous complete pair.  Such a file is taken for ours (so that saving goes on after
    the restart) when the resume data beside it is ours and it reads as a pose graph of
    dimension ``dim`` without unknown tags (the rename is atomic: a save's g2o file is
    always whole); a text file of user data put there is not.  ``None``: no such file
    (absent, recorded by the resume data, or not a pose graph).
    """
    from graph_slam_backend.io.g2o import G2oReport, read_g2o

    g2o, sidecar, _, previous_sidecar = save_slots(path)
    if not g2o.is_file() or not _is_our_sidecar(sidecar):
        return None
    digest = file_sha256(g2o)
    recorded = {recorded_g2o_sha256(sidecar)}
    if previous_sidecar.exists() and _is_our_sidecar(previous_sidecar):
        recorded.add(recorded_g2o_sha256(previous_sidecar))
    if digest in recorded:
        return None
    report = G2oReport()
    try:
        graph = read_g2o(g2o, report)
    except Exception:  # any parse error: not a save's g2o file
        return None
    return digest if graph.dim == dim and not report.unknown_tags else None
