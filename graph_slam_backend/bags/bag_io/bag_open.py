"""Open a bag for reading, falling back when ``metadata.yaml`` or the MCAP file is damaged.

In order, for a rosbag2 folder, a folder holding one ``.mcap``, or a bare storage file:

1. ``rosbags``' reader on the path as given;
2. a folder whose ``metadata.yaml`` is missing, or cannot be used (damaged YAML, missing
   keys, files it lists that are not there) while the folder holds exactly one ``.mcap``:
   ``rosbags`` on that ``.mcap`` directly, with a warning;
3. an ``.mcap`` that ``rosbags`` refuses (cut short, no summary or footer, a damaged
   record): its readable part (:class:`~graph_slam_backend.bags.bag_io.mcap_salvage.SalvagedMcap`),
   with a warning that says what was lost.

Nothing is ever written to the bag.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graph_slam_backend.bags.bag_io.mcap_salvage import (
    SalvagedMcap,
    SalvageReport,
    rosbag2_custom_data,
)

__all__ = ["OpenedBag", "mcap_file_of", "open_bag_handle", "salvage_mcap"]


@dataclass
class OpenedBag:
    """An open reader handle and how it was reached.

    Attributes
    ----------
    handle
        An open ``rosbags.rosbag2.Reader`` or :class:`SalvagedMcap`.
    warnings
        What the fallbacks did (empty when the bag opened as given).
    damage
        The salvage report of a damaged ``.mcap``, or ``None``.
    """

    handle: Any
    warnings: list[str] = field(default_factory=list)
    damage: SalvageReport | None = None


def open_bag_handle(path: Path) -> OpenedBag:
    """Open the bag at ``path`` (see the module docstring).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If a folder has no usable ``metadata.yaml`` and not exactly one ``.mcap``, or a file
        is not an MCAP file.
    rosbags.rosbag2.ReaderError
        If ``rosbags`` refuses a bag that has no fallback (SQLite storage, split bags).
    """
    if not path.exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    if not path.is_dir():
        return _open_file(path, [])
    files = sorted(path.glob("*.mcap"))
    if not (path / "metadata.yaml").exists():
        if len(files) != 1:
            raise ValueError(
                f"{path} has no metadata.yaml and {len(files)} .mcap files (expected one)")
        return _open_file(files[0], [f"{path} has no metadata.yaml: reading {files[0].name} "
                                     "directly"])
    try:
        return OpenedBag(_opened(path))
    except Exception as exc:  # rosbags' errors are not all ReaderError (bad YAML shapes)
        if len(files) != 1:
            raise
        folder_error = exc
    try:
        handle = _opened(files[0])
    except Exception as exc:  # the .mcap itself is damaged
        return salvage_mcap(files[0], [], exc, _folder_custom_data(path))
    return OpenedBag(handle, [f"{path}/metadata.yaml cannot be used ({folder_error}): "
                              f"reading {files[0].name} directly"])


def _opened(path: Path) -> Any:
    """Open ``path`` with ``rosbags``' reader and return it."""
    from rosbags.rosbag2 import Reader

    reader = Reader(path)
    reader.open()
    return reader


def _open_file(path: Path, warnings: list[str]) -> OpenedBag:
    """Open a storage file with ``rosbags``, or salvage it if it is an ``.mcap``."""
    try:
        return OpenedBag(_opened(path), warnings)
    except Exception as exc:
        if path.suffix != ".mcap":
            raise
        return salvage_mcap(path, warnings, exc, {})


def salvage_mcap(path: Path, warnings: list[str], error: Exception,
                 custom_data: dict[str, str]) -> OpenedBag:
    """Open the readable part of a damaged ``.mcap``; the warning says what was lost.

    Parameters
    ----------
    path
        The ``.mcap`` file.
    warnings
        Warnings so far (the salvage's is added).
    error
        Why ``rosbags`` refused it.
    custom_data
        ``custom_data`` to keep if the file's own is lost.
    """
    handle = SalvagedMcap(path, custom_data, reader_error=str(error) or type(error).__name__)
    handle.open()
    return OpenedBag(handle, [*warnings, f"{path}: {handle.report.describe()}"], handle.report)


def mcap_file_of(handle: Any) -> Path | None:
    """Return the one ``.mcap`` file an open ``rosbags`` reader reads, or ``None``."""
    storage = getattr(handle, "storage", None)
    files = [Path(s.path) for s in getattr(storage, "storages", [storage]) if s is not None]
    if len(files) == 1 and files[0].suffix == ".mcap":
        return files[0]
    return None


def _folder_custom_data(folder: Path) -> dict[str, str]:
    """``custom_data`` of a folder's ``metadata.yaml`` if it reads, else empty."""
    try:
        return rosbag2_custom_data((folder / "metadata.yaml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        return {}
