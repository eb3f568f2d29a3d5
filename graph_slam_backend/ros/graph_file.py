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
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from graph_slam_backend.backend.config import BackendConfig
from graph_slam_backend.backend.facade import Backend
from graph_slam_backend.backend.persistence import remove_stray_temporaries, saved_files
from graph_slam_backend.backend.session import Session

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
        The file exists but cannot be resumed from (it is never overwritten then).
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
        #: ``saves``, ``saves_failed``: counts for ``~/stats``.
        self.counts = {"saves": 0, "saves_failed": 0}

    def _state_key(self) -> tuple:
        """Return a key that changes whenever the saved state would (caller holds the lock)."""
        b = self._session.backend
        return (id(b), b.num_keyframes, b.graph.num_edges, b.last_odometry_stamp,
                b.pending_closures, b.counters.get("optimizations"))

    def save(self, why: str, only_if_changed: bool = False) -> tuple[bool, str]:
        """Save; ``(success, message)`` (also logged).  ``why`` prefixes the log line."""
        chosen = self._path()
        if not chosen and self._default is None:
            return False, "graph_file parameter is empty: nothing to save to"
        path = Path(os.path.expanduser(chosen)) if chosen else self._default
        where = "" if chosen else " (graph_file is empty: the default file under ROS_HOME)"
        try:
            with self._lock:
                backend = self._session.backend
                if backend.num_keyframes == 0:  # read_g2o refuses a file without poses
                    return False, f"the graph is empty: nothing saved ({path} left as it is)"
                key = (path, self._state_key())
                if only_if_changed and key == self._saved_key:
                    return True, "unchanged since the last save"
                made = [] if chosen else make_folders(path.parent)
                sidecar = backend.save(path)
                self._saved_key = key
                size = (backend.num_keyframes, backend.graph.num_edges)
            unshared = share_with_group(path)
        except Exception as exc:
            self._failed(why, f"saving to {path} failed: {exc}")
            return False, f"saving to {path} failed: {exc}"
        self.counts["saves"] += 1
        created = f", created {', '.join(map(str, made))}" if made else ""
        message = (f"saved {size[0]} keyframes, {size[1]} edges to {path}{where} (resume data "
                   f"{sidecar}{created}){unshared}")
        if self._failing_since_log is not None:
            failed, self._failing_since_log, self._failures_unlogged = (
                self._failures_unlogged, None, 0)
            message += f"; saving works again ({failed} more failed attempts not logged)"
        self._logger.info(f"{why}: {message}")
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
