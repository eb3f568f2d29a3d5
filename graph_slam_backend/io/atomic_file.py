"""Crash-safe file writes: a temporary file in the same folder, fsync, rename, fsync folder.

After a crash at any point the file is either the previous complete version or the new one;
a crash can leave a temporary file beside it (:func:`stray_temporaries` finds them).
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from pathlib import Path

__all__ = ["atomic_write_text", "keep_previous", "stray_temporaries"]

#: ``tempfile.mkstemp``'s random part (letters, digits, underscore) and our pid-named links.
_TEMPORARY = r"\.(?:[a-z0-9_]+|\d+\.link)\.tmp"


def _folder(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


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


def _remove_quietly(path: str | os.PathLike) -> None:
    """Remove a temporary after an error; a failure here must not hide the error."""
    with contextlib.suppress(OSError):
        os.unlink(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` with ``text`` (UTF-8) atomically (the ``*.tmp`` is removed on error)."""
    path = Path(path)
    folder = _folder(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        _remove_quietly(tmp)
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
    try:
        os.replace(tmp, previous)
    except BaseException:
        _remove_quietly(tmp)
        raise
    _fsync_folder(_folder(path))


def stray_temporaries(path: str | os.PathLike) -> list[Path]:
    """Return the temporary files that interrupted writes of ``path`` left beside it."""
    path = Path(path)
    pattern = re.compile(re.escape(path.name) + _TEMPORARY)
    try:
        names = os.listdir(_folder(path))
    except FileNotFoundError:
        return []
    return sorted(_folder(path) / name for name in names if pattern.fullmatch(name))
