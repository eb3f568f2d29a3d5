"""The node's ``graph_file``: resume at start-up, ``~/save_graph``, autosave (rclpy-free).

With ``graph_file`` empty (the shipped configuration) nothing is resumed and saves go to
:func:`default_graph_file`, ``$ROS_HOME/graph_slam_backend/[<namespace>/]<node name>.g2o``
(``ROS_HOME`` unset: ``~/.ros``), beside it the resume data and the previous pair
(:func:`~graph_slam_backend.backend.persistence.saved_files`).  Missing folders are created
with mode :data:`FOLDER_MODE` and the saved files get :data:`FILE_MODE`, whatever the umask:
readable by the group (a colleague, a backup or a map server under another user of the
group), never by others.

At start-up the temporary files that a killed save left are removed, and the newest
complete saved pair is resumed (:mod:`graph_slam_backend.backend.persistence`).  A failing
autosave (a full or read-only disk) is logged at most once per
:data:`AUTOSAVE_ERROR_LOG_PERIOD_S` with the number of failures since the last log line,
and once more when saving works again; ``~/save_graph`` always answers with the error.

Never another's file: before every save (``~/save_graph``, autosave, the save at shutdown)
each of the four save files that exists must be a save of this back-end
(:func:`~graph_slam_backend.backend.save_ownership.foreign_files`: resume data of ours, g2o
files whose hash it records or that this node wrote, or the g2o file of a save interrupted
before start-up).  A foreign file stops saving: nothing is written there, one error is
logged (until a save succeeds again), every refused save is counted
(``saves_refused_foreign``) and the map stays in memory; at shutdown it goes to an archive
instead, so that it is not lost with the process.

``~/reset`` keeps what it clears (:meth:`GraphFile.reset`): the map is first saved to an
archive beside the save path (:mod:`graph_slam_backend.backend.reset_archives`), the newest
``reset_archives`` of which are kept; if that fails the reset is refused and the map kept.
The log line names the archive and how to resume from it.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from graph_slam_backend.backend.facade import Backend
from graph_slam_backend.backend.persistence import remove_stray_temporaries, saved_files
from graph_slam_backend.backend.reset_archives import archive_path, prune
from graph_slam_backend.backend.save_ownership import (
    foreign_files,
    interrupted_save_g2o,
    vouched_hashes,
)
from graph_slam_backend.params.config import BackendConfig
from graph_slam_backend.session.driver import Session

__all__ = [
    "AUTOSAVE_ERROR_LOG_PERIOD_S",
    "FILE_MODE",
    "FOLDER_MODE",
    "GraphFile",
    "StartupError",
    "default_graph_file",
    "initial_backend",
    "ros_home",
]

#: A failing autosave is logged at most once per this many seconds.
AUTOSAVE_ERROR_LOG_PERIOD_S = 60.0
#: Mode of the saved files: read-write for the owner, readable by the group.
FILE_MODE = 0o640
#: Mode of the folders a save creates.
FOLDER_MODE = 0o750
#: The folder under ``ROS_HOME`` of the saves made with an empty ``graph_file``.
DEFAULT_FOLDER = "graph_slam_backend"


class StartupError(RuntimeError):
    """The node cannot start (invalid parameter, unusable ``graph_file``)."""


def ros_home(environ: Mapping[str, str] = os.environ) -> Path:
    """Return ``$ROS_HOME`` (``~`` expanded), else ``~/.ros``, as ROS 2 itself does."""
    return Path(os.path.expanduser(environ.get("ROS_HOME", "").strip() or "~/.ros"))


def default_graph_file(node_name: str, namespace: str = "/",
                       environ: Mapping[str, str] = os.environ) -> Path:
    """Where an empty ``graph_file`` saves: ``<ROS_HOME>/graph_slam_backend/[<ns>/]<name>.g2o``.

    One file per node: two namespaced back-ends on one machine do not overwrite each other.
    """
    folder = ros_home(environ) / DEFAULT_FOLDER
    return folder.joinpath(*[part for part in namespace.split("/") if part], f"{node_name}.g2o")


def make_folders(folder: Path) -> list[Path]:
    """Create the missing folders down to ``folder``, each :data:`FOLDER_MODE`; return them."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    for path in reversed(missing):
        path.mkdir(exist_ok=True)
        os.chmod(path, FOLDER_MODE)  # mkdir's mode is masked by the umask
    return missing[::-1]


def share_with_group(path: Path) -> str:
    """Give the saved files at ``path`` (both pairs) :data:`FILE_MODE` (they are made 0600).

    Returns
    -------
    str
        ``""``, or why a file keeps its mode (e.g. another user's ``.prev``).
    """
    try:
        for saved in saved_files(path):
            os.chmod(saved, FILE_MODE)
    except OSError as exc:
        return f"; not made group-readable: {exc}"
    return ""


def initial_backend(config: BackendConfig, graph_file: str, logger: Any) -> Backend:
    """Resume a back-end from ``graph_file`` if it exists, else create a new one.

    Raises
    ------
    StartupError
        The file exists but cannot be resumed from, or one of the save files there is not
        a save of this back-end (:func:`foreign_files`; the g2o file of a save interrupted
        by a kill counts as one, :func:`interrupted_save_g2o`): it is never overwritten.
    """
    path = os.path.expanduser(graph_file) if graph_file else ""
    if not path:
        return Backend(config)
    for stray in remove_stray_temporaries(path):
        logger.info(f"removed {stray}, left by an interrupted save")
    if not saved_files(path):
        return Backend(config)
    try:
        backend = Backend.load(path, config)
    except Exception as exc:  # any unreadable / foreign file: refuse to overwrite it
        raise StartupError(
            f"graph_file {path!r}: cannot resume from it ({exc}); move it away or set "
            f"graph_file to another path"
        ) from None
    try:
        interrupted = interrupted_save_g2o(path, config.dim)
        foreign = foreign_files(path, () if interrupted is None else {interrupted})
    except OSError as exc:
        foreign = [f"cannot read it: {exc}"]
    if foreign:
        raise StartupError(
            f"graph_file {path!r}: {'; '.join(foreign)}; it is never overwritten: move it "
            f"away or set graph_file to another path"
        )
    logger.info(
        f"resumed from {path}: {backend.num_keyframes} keyframes, "
        f"{backend.graph.num_edges} edges"
    )
    return backend


class GraphFile:
    """Saves the session's back-end to ``graph_file`` (``Backend.save``: atomic g2o + resume data).

    Parameters
    ----------
    session, lock
        The driver and the lock that guards it.
    path
        The current ``graph_file`` parameter (read at every save).
    logger
        The node's logger.
    default
        Where to save while ``path()`` is empty (:func:`default_graph_file`; its missing
        folders are created); ``None``: such a save fails.
    clock
        Seconds on a monotonic clock (the autosave error throttle).

    The files at the save path when it is made are the start-up state: the g2o file of a
    save interrupted before it (:func:`interrupted_save_g2o`) counts as this node's.
    """

    def __init__(self, session: Session, lock: threading.Lock, path: Callable[[], str],
                 logger: Any, default: Path | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._session = session
        self._lock = lock
        self._path = path
        self._default = default
        self._logger = logger
        self._clock = clock
        self._saved_key: tuple | None = None
        self._failures_unlogged = 0
        self._failing_since_log: float | None = None  # clock() of the last error logged
        self._foreign_logged = False  # the foreign-file error was logged (until a save works)
        self._known: tuple[Path | None, set[str]] = (None, set())  # (path, g2o hashes vouched)
        #: Counts for ``~/stats``: ``saves``, ``saves_failed``, ``saves_refused_foreign``
        #: (a foreign file at the save path), ``archives_written``, ``archives_failed``
        #: (``~/reset`` refused), ``archives_removed`` (older than ``reset_archives``).
        self.counts = dict.fromkeys(("saves", "saves_failed", "saves_refused_foreign",
                                     "archives_written", "archives_failed",
                                     "archives_removed"), 0)
        target = self._target()
        if target is not None:
            try:
                interrupted = interrupted_save_g2o(target[0], session.backend.config.dim)
            except OSError:
                interrupted = None
            self._known = (target[0], set() if interrupted is None else {interrupted})

    def _state_key(self) -> tuple:
        """Return a key that changes whenever the saved state would (caller holds the lock)."""
        b = self._session.backend
        return (id(b), b.num_keyframes, b.graph.num_edges, b.last_odometry_stamp,
                b.pending_closures, b.counters.get("optimizations"))

    def _target(self) -> tuple[Path, str] | None:
        """``(path, note)``: where a save goes now and how the log names it; ``None``: nowhere."""
        chosen = self._path()
        if chosen:
            return Path(os.path.expanduser(chosen)), ""
        if self._default is None:
            return None
        return self._default, " (graph_file is empty: the default file under ROS_HOME)"

    def _vouch(self, path: Path) -> None:
        """Remember the g2o files at ``path`` as this node's (after saving or checking them)."""
        try:
            self._known = (path, vouched_hashes(path))
        except OSError:
            pass

    def save(self, why: str, only_if_changed: bool = False,
             rescue: bool = False) -> tuple[bool, str]:
        """Save; ``(success, message)`` (also logged).  ``why`` prefixes the log line.

        ``rescue``: if a foreign file refuses the save, archive the map beside it instead (the
        save at shutdown: the map would be lost with the process).
        """
        target = self._target()
        if target is None:
            return False, "graph_file parameter is empty: nothing to save to"
        path, where = target
        try:
            with self._lock:
                backend = self._session.backend
                if backend.num_keyframes == 0:  # read_g2o refuses a file without poses
                    return False, f"the graph is empty: nothing saved ({path} left as it is)"
                known = self._known[1] if self._known[0] == path else set()
                foreign = foreign_files(path, known)  # also for an unchanged map: the last
                if foreign:  # save may be gone, replaced by the foreign file
                    return self._refused(why, path, foreign, rescue)
                key = (path, self._state_key())
                if only_if_changed and key == self._saved_key:
                    return True, "unchanged since the last save"
                made = [] if where == "" else make_folders(path.parent)
                try:
                    sidecar = backend.save(path)
                finally:
                    self._vouch(path)
                self._saved_key = key
                size = (backend.num_keyframes, backend.graph.num_edges)
            unshared = share_with_group(path)
        except Exception as exc:
            self._failed(why, f"saving to {path} failed: {exc}")
            return False, f"saving to {path} failed: {exc}"
        self.counts["saves"] += 1
        self._foreign_logged = False
        created = f", created {', '.join(map(str, made))}" if made else ""
        message = (f"saved {size[0]} keyframes, {size[1]} edges to {path}{where} (resume data "
                   f"{sidecar}{created}){unshared}")
        if self._failing_since_log is not None:
            failed, self._failing_since_log, self._failures_unlogged = (
                self._failures_unlogged, None, 0)
            message += f"; saving works again ({failed} more failed attempts not logged)"
        self._logger.info(f"{why}: {message}")
        return True, message

    def _refused(self, why: str, path: Path, foreign: list[str],
                 rescue: bool) -> tuple[bool, str]:
        """Refuse a save over foreign files: count, log once, archive if ``rescue`` (locked)."""
        self.counts["saves_refused_foreign"] += 1
        keyframes = self._session.backend.num_keyframes
        message = (f"not saved: {path} is not a save of this back-end ({'; '.join(foreign)}); "
                   f"it is never overwritten. Saving there has stopped, the map "
                   f"({keyframes} keyframes) stays in memory: move the file away and call "
                   f"~/save_graph, or restart the node with graph_file set to another path")
        if rescue:
            try:
                archive = self._archive(path)
            except Exception as exc:
                message += f"; archiving the map beside it failed too: {exc}; the map is lost"
                self._logger.error(f"{why}: {message}")
                return False, message
            message = (f"not saved: {path} is not a save of this back-end "
                       f"({'; '.join(foreign)}); it is left as it is, the map "
                       f"({keyframes} keyframes) is in {archive} instead (resume from it with "
                       f"-p graph_file:={archive})")
            self._logger.error(f"{why}: {message}")
            return False, message
        if not self._foreign_logged:
            self._foreign_logged = True
            self._logger.error(f"{why}: {message} (logged once; every refused save is counted "
                               f"as saves_refused_foreign in ~/stats)")
        return False, message

    def _archive(self, path: Path) -> Path:
        """Save the back-end to a new archive beside ``path``; return it (lock held; raises)."""
        if self._path() == "":
            make_folders(path.parent)
        archive = archive_path(path)
        try:
            self._session.backend.save(archive)
        except BaseException:
            self.counts["archives_failed"] += 1
            raise
        self.counts["archives_written"] += 1
        share_with_group(archive)
        return archive

    def reset(self, clear: Callable[[], None]) -> tuple[bool, str]:
        """``~/reset``: archive the map beside the save path, then ``clear()`` it (under the lock).

        An empty graph is cleared without an archive.  If the archive cannot be written the
        map is kept and the reset refused.  Archives beyond the newest ``reset_archives``
        are removed afterwards (:func:`~graph_slam_backend.backend.reset_archives.prune`).

        Returns
        -------
        (bool, str)
            Whether the graph was cleared, and the message (also logged).
        """
        target = self._target()
        with self._lock:
            backend = self._session.backend
            size = (backend.num_keyframes, backend.graph.num_edges)
            if size[0] == 0:
                clear()
                return True, "the graph was empty: nothing to archive"
            if target is None:
                return False, "reset refused, the map is kept: graph_file is empty and there " \
                              "is no default file to archive it beside"
            try:
                archive = self._archive(target[0])
            except Exception as exc:
                message = (f"reset refused, the map ({size[0]} keyframes) is kept: archiving "
                           f"it beside {target[0]} failed: {exc}")
                self._logger.error(f"~/reset: {message}")
                return False, message
            clear()
            keep = backend.config.reset_archives
        message = (f"the map of {size[0]} keyframes, {size[1]} edges is archived in "
                   f"{archive} (resume data {archive}.json), which no later save touches; to "
                   f"resume from it, restart the node with -p graph_file:={archive} (saves then "
                   f"go there; copy it first to keep the archive as it is), or optimize it "
                   f"offline: ros2 run graph_slam_backend optimize {archive}")
        self._logger.info(f"~/reset: {message}")
        try:
            removed, kept = prune(target[0], keep)
        except OSError as exc:
            self._logger.warning(f"~/reset: removing archives beyond reset_archives = {keep} "
                                 f"failed: {exc}")
            return True, message
        self.counts["archives_removed"] += len(removed)
        if removed:
            self._logger.info(f"~/reset: removed {len(removed)} archives beyond reset_archives "
                              f"= {keep}: {', '.join(map(str, removed))}")
        if kept:
            self._logger.warning(f"~/reset: kept {', '.join(map(str, kept))} beyond "
                                 f"reset_archives = {keep}: not exactly an archive save "
                                 f"(resumed from and saved to, or not this back-end's)")
        return True, message

    def _failed(self, why: str, message: str) -> None:
        """Count a failed save; log it (an autosave's at most once per throttle period)."""
        self.counts["saves_failed"] += 1
        now = self._clock()
        last = self._failing_since_log
        if why == "autosave" and last is not None and now - last < AUTOSAVE_ERROR_LOG_PERIOD_S:
            self._failures_unlogged += 1
            return
        unlogged, self._failures_unlogged = self._failures_unlogged, 0
        self._failing_since_log = now
        more = f" ({unlogged} more failed autosaves since the last message)" if unlogged else ""
        self._logger.error(f"{why}: {message}{more}; the newest complete save is kept; "
                           f"autosave errors are logged at most every "
                           f"{AUTOSAVE_ERROR_LOG_PERIOD_S:g} s")
