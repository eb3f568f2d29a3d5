"""Crash-safe file writes: a temporary file in the same folder, fsync, rename, fsync folder.

After a crash at any point the file is either the previous complete version or the new one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` with ``text`` atomically (a leftover ``*.tmp`` is removed on error)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_folder(folder)


def keep_previous(path: str | os.PathLike, previous: str | os.PathLike) -> None:
    """Make ``previous`` a hard link to the current ``path`` (atomically), if it exists."""
    path, previous = Path(path), Path(previous)
    if not path.exists():
        return
    tmp = previous.with_name(previous.name + f".{os.getpid()}.link.tmp")
    if tmp.exists():
        tmp.unlink()
    os.link(path, tmp)
    os.replace(tmp, previous)
    _fsync_folder(path.parent if str(path.parent) else Path("."))
