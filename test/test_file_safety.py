"""Saves never replace another's file, and ``~/reset`` keeps the map it clears (ROS-free).

* :func:`~graph_slam_backend.backend.save_ownership.foreign_files` tells this back-end's
  saves from anything else at the four save files (text, JSON, another g2o, a folder);
* :class:`~graph_slam_backend.ros.graph_file.GraphFile` refuses every save over a foreign
  file (counted, logged once, nothing written), archives the map at shutdown instead, and
  goes on after a save interrupted before start-up;
* :meth:`GraphFile.reset` archives the map beside the save path (also the default one under
  ``ROS_HOME``), the archive resumes, later saves leave it as it is, the newest
  ``reset_archives`` are kept, and a reset that cannot archive is refused with the map kept.

The node does the same over DDS in ``test/test_node_file_safety.py``.
"""

from __future__ import annotations

import shutil
import threading
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from recording_logger import Logger

from graph_slam_backend.backend import Backend
from graph_slam_backend.backend.persistence import saved_files, sidecar_path
from graph_slam_backend.backend.reset_archives import archive_path, archives, prune
from graph_slam_backend.backend.save_ownership import foreign_files, interrupted_save_g2o
from graph_slam_backend.io.g2o import format_g2o
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.ros.graph_file import GraphFile
from graph_slam_backend.session.driver import Session
from msg_adapters import parse_frame_id_stamp

COV6 = np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.001]).ravel()
USER_DATA = "my notes: not a map\n"


def grown(session_or_backend, first: int, count: int) -> None:
    """``count`` odometry messages 1 m apart from message ``first`` (each one a keyframe)."""
    for k in range(first, first + count):
        session_or_backend.odometry(10**12 + k * 10**8, [1.0 * k, 0, 0, 0, 0, 0, 1], COV6) \
            if isinstance(session_or_backend, Session) else \
            session_or_backend.add_odometry(10**12 + k * 10**8,
                                            np.array([1.0 * k, 0, 0, 0, 0, 0, 1]), COV6)


def saved_then_grown(path: Path, saved: int, more: int) -> Backend:
    """A back-end of ``saved`` keyframes saved to ``path``, then ``more`` keyframes grown."""
    backend = Backend(BackendConfig())
    grown(backend, 0, saved)
    backend.save(path)
    grown(backend, saved, more)
    return backend


def session(keyframes: int = 0, **config) -> Session:
    s = Session(Backend(BackendConfig(mode="2d", **config)), parse_frame_id_stamp)
    grown(s, 0, keyframes)
    return s


def graph_file(s: Session, path: Path | str, default: Path | None = None) -> GraphFile:
    return GraphFile(s, threading.Lock(), lambda: str(path), Logger(), default)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# ------------------------------------------------------------------------ foreign_files
def test_our_saves_are_ours_and_anything_else_is_foreign(tmp_path: Path) -> None:
    path = tmp_path / "map.g2o"
    assert foreign_files(path) == []  # nothing there
    saved_then_grown(path, 3, 2).save(path)  # the previous pair too
    assert len(saved_files(path)) == 4 and foreign_files(path) == []

    other = Backend(BackendConfig())
    grown(other, 10, 2)  # another map's g2o file
    for slot, content in ((path, USER_DATA), (sidecar_path(path), '{"format": "other"}\n'),
                          (tmp_path / "map.g2o.prev", format_g2o(other.graph))):
        kept = slot.read_bytes()
        slot.write_text(content)
        found = foreign_files(path)  # (foreign resume data also leaves its g2o unvouched)
        assert found and found[0].startswith(f"{slot}: not "), found
        slot.write_bytes(kept)
    assert foreign_files(path) == []

    folder = tmp_path / "folder.g2o"
    folder.mkdir()
    assert foreign_files(folder) == [f"{folder}: not a regular file"]


def test_an_interrupted_save_is_told_from_user_data(tmp_path: Path) -> None:
    """A kill between the renames leaves a new g2o file beside older resume data."""
    path = tmp_path / "map.g2o"
    backend = saved_then_grown(path, 3, 2)
    path.write_text(format_g2o(backend.graph))  # the new g2o, renamed in before the kill
    assert foreign_files(path) != []  # its hash is in no resume data
    digest = interrupted_save_g2o(path, 2)
    assert digest is not None and foreign_files(path, {digest}) == []
    assert interrupted_save_g2o(path, 3) is None  # another dimension: not this back-end's
    path.write_text(USER_DATA)
    assert interrupted_save_g2o(path, 2) is None
    path.write_text("VERTEX_SE2 0 0 0 0\nmy notes\n")  # parses, but with unknown tags
    assert interrupted_save_g2o(path, 2) is None


# ---------------------------------------------------------------------------- GraphFile
def test_a_foreign_file_stops_saving_and_is_never_written(tmp_path: Path) -> None:
    s = session(keyframes=5)
    path = tmp_path / "map.g2o"
    path.write_text(USER_DATA)
    files = graph_file(s, path)
    before = snapshot(tmp_path)
    for why in ("autosave", "autosave", "~/save_graph", "autosave"):
        ok, message = files.save(why, only_if_changed=why == "autosave")
        assert not ok and "is not a save of this back-end" in message, message
        assert "stays in memory" in message and "move the file away" in message
    assert snapshot(tmp_path) == before  # nothing written, not even the resume data
    assert files.counts["saves_refused_foreign"] == 4 and files.counts["saves"] == 0
    assert files._logger.count("error", "not saved") == 1  # one clear error
    assert s.backend.num_keyframes == 5

    path.unlink()  # the file moved away: saving works again, and logs the next refusal
    assert files.save("~/save_graph")[0]
    path.write_text(USER_DATA)
    grown(s, 5, 1)
    assert not files.save("autosave", only_if_changed=True)[0]
    assert files._logger.count("error", "not saved") == 2


def test_a_file_put_over_the_last_save_is_refused_though_the_map_is_unchanged(
        tmp_path: Path) -> None:
    """The map was saved; a user file then took its place: the save is gone, not unchanged."""
    s = session(keyframes=4)
    path = tmp_path / "map.g2o"
    files = graph_file(s, path)
    assert files.save("autosave", only_if_changed=True)[0]
    assert files.save("autosave", only_if_changed=True) == (
        True, "unchanged since the last save")
    path.write_text(USER_DATA)
    ok, message = files.save("autosave", only_if_changed=True)
    assert not ok and "is not a save of this back-end" in message
    ok, message = files.save("shutdown", only_if_changed=True, rescue=True)
    assert not ok and path.read_text() == USER_DATA
    (archive,) = archives(path)
    assert Backend.load(archive, BackendConfig()).num_keyframes == 4


def test_the_shutdown_save_archives_the_map_beside_a_foreign_file(tmp_path: Path) -> None:
    s = session(keyframes=4)
    path = tmp_path / "map.g2o"
    path.write_text(USER_DATA)
    files = graph_file(s, path)
    ok, message = files.save("shutdown", only_if_changed=True, rescue=True)
    assert not ok and path.read_text() == USER_DATA
    (archive,) = archives(path)
    assert str(archive) in message and f"-p graph_file:={archive}" in message
    assert Backend.load(archive, BackendConfig()).num_keyframes == 4
    assert files.counts["archives_written"] == 1


def test_saving_goes_on_after_a_save_interrupted_before_start_up(tmp_path: Path) -> None:
    path = tmp_path / "map.g2o"
    backend = saved_then_grown(path, 3, 2)
    for name in ("map.g2o", "map.g2o.json"):  # the save keeps the previous pair, then
        shutil.copy(tmp_path / name, tmp_path / name.replace(".g2o", ".g2o.prev"))
    path.write_text(format_g2o(backend.graph))  # renames the new g2o in: killed there
    resumed = Session(Backend.load(path, BackendConfig()), parse_frame_id_stamp)
    files = graph_file(resumed, path)
    grown(resumed, 5, 1)
    ok, message = files.save("autosave")
    assert ok, message
    assert foreign_files(path) == []


# -------------------------------------------------------------------------------- reset
def test_reset_archives_the_map_and_later_saves_leave_the_archive(tmp_path: Path) -> None:
    s = session(keyframes=6)
    path = tmp_path / "map.g2o"
    files = graph_file(s, path)
    assert files.save("~/save_graph")[0]
    ok, message = files.reset(s.reset)
    assert ok and s.backend.num_keyframes == 0
    (archive,) = archives(path)
    assert archive.name.startswith("map.") and archive.suffix == ".g2o"
    assert f"-p graph_file:={archive}" in message and f"optimize {archive}" in message
    kept = snapshot(tmp_path)
    grown(s, 100, 2)
    for _ in range(3):  # the new map, saved over and over: the archive stays as it is
        grown(s, 102 + _, 1)
        assert files.save("autosave", only_if_changed=True)[0]
    assert {name: data for name, data in snapshot(tmp_path).items()
            if name.startswith(archive.name)} == {
        name: data for name, data in kept.items() if name.startswith(archive.name)}
    assert Backend.load(archive, BackendConfig()).num_keyframes == 6
    assert Backend.load(path, BackendConfig()).num_keyframes == 5

    empty = session()
    ok, message = graph_file(empty, path).reset(empty.reset)
    assert ok and "nothing to archive" in message and len(archives(path)) == 1


def test_reset_without_graph_file_archives_under_ros_home(tmp_path: Path) -> None:
    default = tmp_path / "ros_home" / "graph_slam_backend" / "graph_slam_backend.g2o"
    s = session(keyframes=3)
    files = graph_file(s, "", default=default)
    ok, message = files.reset(s.reset)
    assert ok, message
    (archive,) = archives(default)
    assert archive.parent == default.parent and str(archive) in message
    assert Backend.load(archive, BackendConfig()).num_keyframes == 3


def test_a_reset_that_cannot_archive_keeps_the_map(tmp_path: Path) -> None:
    s = session(keyframes=3)
    files = graph_file(s, tmp_path / "missing-folder" / "map.g2o")
    ok, message = files.reset(s.reset)
    assert not ok and "reset refused" in message and "is kept" in message
    assert s.backend.num_keyframes == 3 and files.counts["archives_failed"] == 1


def test_the_newest_archives_are_kept_and_only_archive_saves_removed(tmp_path: Path) -> None:
    path = tmp_path / "map.g2o"
    when = datetime(2026, 12, 25, 2, 1, 0, tzinfo=UTC)
    made = []
    for k in range(4):
        backend = Backend(BackendConfig())
        grown(backend, 0, 2 + k)
        made.append(archive_path(path, when))  # all in one second: -2, -3, -4
        backend.save(made[-1])
    assert [p.name for p in made] == ["map.2026-12-25T02-01-00.g2o",
                                      "map.2026-12-25T02-01-00-2.g2o",
                                      "map.2026-12-25T02-01-00-3.g2o",
                                      "map.2026-12-25T02-01-00-4.g2o"]
    assert archives(path) == made
    Backend.load(made[1], BackendConfig()).save(made[1])  # resumed from and saved to: in use
    (tmp_path / "map.2026-12-24T00-00-00.g2o").write_text(USER_DATA)  # not an archive save
    removed, kept = prune(path, 2)
    assert removed == [made[0]]
    assert kept == [tmp_path / "map.2026-12-24T00-00-00.g2o", made[1]]
    assert not made[0].exists() and not sidecar_path(made[0]).exists()
    assert all(p.exists() for p in made[1:])
    with pytest.raises(ValueError, match="keep"):
        prune(path, 0)


def test_start_up_refuses_a_foreign_file_beside_complete_saves(tmp_path: Path) -> None:
    """Resuming would fall back to the previous pair; the foreign file would then be lost."""
    from graph_slam_backend.ros.graph_file import StartupError, initial_backend

    path = tmp_path / "map.g2o"
    saved_then_grown(path, 3, 1).save(path)
    assert initial_backend(BackendConfig(), str(path), Logger()).num_keyframes == 4
    path.write_text(USER_DATA)
    with pytest.raises(StartupError, match="not a g2o file this back-end saved"):
        initial_backend(BackendConfig(), str(path), Logger())
    assert path.read_text() == USER_DATA
