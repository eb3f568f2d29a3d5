"""Saves that fail, are killed or repeat never lose the newest complete save.

A fault injector wraps the file-system calls of :mod:`graph_slam_backend.io.atomic_file`
and :mod:`graph_slam_backend.backend.persistence` (create, write, fsync, rename, link,
unlink, read) and makes the ``k``-th call of a save raise: an ``OSError`` (a full or
read-only disk: that call fails, the rest of the code runs), or a kill (that call and every
later one raise :class:`Killed`, which no ``except OSError`` catches: nothing runs after it,
as after ``kill -9``).  Hypothesis draws sequences of saves, each of a grown or the same
graph, with a fault at a random call or none, and checks after every save that
:meth:`Backend.load` returns the newest save that completed (or a later one whose files
were all in place when the kill came) and never fails once a save completed.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import logging
import os
import pathlib
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graph_slam_backend.backend import Backend, persistence
from graph_slam_backend.params.config import BackendConfig, ConfigError

CONFIG = BackendConfig(mode="2d")
T0 = 1_000_000_000_000
DT = 100_000_000


class Killed(BaseException):  # noqa: N818 - it models a kill, not an error
    """The process was killed at this call (not an ``Exception``: nothing catches it)."""


@dataclass
class FaultInjector:
    """Counts the patched calls; the ``fail_at``-th raises (``mode`` "error" or "kill").

    With ``fail_on_target``, the rename onto that file name raises instead.
    """

    fail_at: int | None = None
    mode: str = "error"
    fail_on_target: str | None = None  # or: fail the rename onto a file of this name
    calls: list[str] = field(default_factory=list)
    killed: bool = False

    def check(self, what: str, *args) -> None:
        self.calls.append(what)
        if self.killed:
            raise Killed(what)
        hit = self.fail_at is not None and len(self.calls) == self.fail_at
        if self.fail_on_target is not None and what == "replace":
            hit = os.path.basename(args[1]) == self.fail_on_target
        if hit:
            if self.mode == "kill":
                self.killed = True
                raise Killed(what)
            raise OSError(errno.ENOSPC, f"injected failure at {what}")

    def wrap(self, what: str, function):
        def wrapped(*args, **kwargs):
            self.check(what, *args)
            return function(*args, **kwargs)
        return wrapped

    @contextlib.contextmanager
    def active(self) -> Iterator[FaultInjector]:
        injector = self
        real_fdopen, real_read_bytes, real_open = os.fdopen, pathlib.Path.read_bytes, open

        class FailingWrites:
            def __init__(self, handle):
                self._handle = handle

            def write(self, text):
                injector.check("write")
                return self._handle.write(text)

            def __getattr__(self, name):
                return getattr(self._handle, name)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                return self._handle.__exit__(*exc)

        def fdopen(*args, **kwargs):
            return FailingWrites(real_fdopen(*args, **kwargs))

        def read_bytes(path):
            injector.check("read")
            return real_read_bytes(path)

        with contextlib.ExitStack() as stack:
            patch = stack.enter_context(pytest.MonkeyPatch.context())
            patch.setattr(tempfile, "mkstemp", self.wrap("create", tempfile.mkstemp))
            patch.setattr(os, "fdopen", fdopen)
            for name in ("fsync", "replace", "link", "unlink"):
                patch.setattr(os, name, self.wrap(name, getattr(os, name)))
            patch.setattr(pathlib.Path, "read_bytes", read_bytes)
            patch.setattr(persistence, "open", self.wrap("read", real_open), raising=False)
            yield self


@functools.cache
def grown_backend(steps: int) -> Backend:
    """A back-end after ``steps`` odometry messages 1 m apart (each one a keyframe; shared)."""
    backend = Backend(CONFIG)
    cov6 = np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.001]).ravel()
    for k in range(steps):
        backend.add_odometry(T0 + k * DT, np.array([k * 1.0, 0, 0, 0, 0, 0, 1.0]), cov6)
    return backend


def identity(backend: Backend) -> tuple[int, int | None]:
    return backend.num_keyframes, backend.last_odometry_stamp


def files_in(folder: pathlib.Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def calls_of_one_save(tmp_path: pathlib.Path) -> list[str]:
    """The patched calls of a save onto a complete pair (the longest kind)."""
    path = tmp_path / "probe" / "graph.g2o"
    path.parent.mkdir()
    grown_backend(2).save(path)
    with FaultInjector().active() as injector:
        grown_backend(3).save(path)
    return injector.calls


SAVE = st.tuples(
    st.booleans(),  # the graph grew since the previous save (else the same is saved again)
    st.one_of(st.none(), st.tuples(st.sampled_from(["error", "kill"]), st.integers(1, 40))),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(saves=st.lists(SAVE, min_size=1, max_size=7))
def test_any_sequence_of_failed_saves_keeps_the_newest_complete_save(saves):
    with tempfile.TemporaryDirectory() as folder:
        path = pathlib.Path(folder) / "graph.g2o"
        steps = 2
        newest_ok: tuple[int, int | None] | None = None  # identity of the newest save that returned
        attempted_since: list[tuple[int, int | None]] = []  # later saves that raised
        for grew, fault in saves:
            steps += grew
            backend = grown_backend(steps)
            injector = FaultInjector(*(fault or (None, "error")))
            try:
                with injector.active():
                    backend.save(path)
            except (OSError, Killed):
                attempted_since.append(identity(backend))
            else:
                newest_ok, attempted_since = identity(backend), []
            if newest_ok is None and not attempted_since:
                continue
            try:
                loaded = Backend.load(path, CONFIG)
            except ValueError:
                assert newest_ok is None, (
                    f"the save of {newest_ok} was lost: {files_in(path.parent)}")
                continue
            got = identity(loaded)
            allowed = ([] if newest_ok is None else [newest_ok]) + attempted_since
            assert got in allowed, (got, allowed, files_in(path.parent))
            if newest_ok is not None:
                assert got >= newest_ok
            assert np.array_equal(loaded.keyframe_stamps(),
                                  grown_backend(got[0]).keyframe_stamps())
        persistence.remove_stray_temporaries(path)
        assert not [n for n in files_in(path.parent) if n.endswith(".tmp")]
        if newest_ok is not None:
            assert identity(Backend.load(path, CONFIG)) >= newest_ok


def test_every_call_of_a_save_is_a_possible_failure_point(tmp_path):
    """The property test reaches every call: a save has fewer calls than it draws."""
    calls = calls_of_one_save(tmp_path)
    assert {"create", "write", "fsync", "replace", "link", "read"} <= set(calls), calls
    assert len(calls) < 40


@pytest.mark.parametrize("mode", ["kill", "error"])
def test_two_saves_interrupted_between_the_renames_in_a_row(tmp_path, mode):
    """The issue's case: twice the g2o file renamed, the sidecar not; the last complete loads."""
    path = tmp_path / "graph.g2o"
    grown_backend(3).save(path)
    grown_backend(4).save(path)
    for steps in (5, 6, 7):
        injector = FaultInjector(mode=mode, fail_on_target="graph.g2o.json")
        with pytest.raises((OSError, Killed)), injector.active():
            grown_backend(steps).save(path)
        assert injector.calls.count("replace") >= 2  # the g2o file was renamed into place
        assert identity(Backend.load(path, CONFIG))[0] == 4
    grown_backend(8).save(path)
    assert identity(Backend.load(path, CONFIG))[0] == 8


@pytest.mark.parametrize("errno_value", [errno.ENOSPC, errno.EROFS])
def test_a_disk_that_refuses_every_write_keeps_the_last_save(tmp_path, errno_value, monkeypatch):
    path = tmp_path / "graph.g2o"
    grown_backend(3).save(path)
    grown_backend(4).save(path)

    def refuse(*args, **kwargs):
        raise OSError(errno_value, os.strerror(errno_value))

    with monkeypatch.context() as patch:
        patch.setattr(tempfile, "mkstemp", refuse)
        patch.setattr(os, "link", refuse)
        for steps in (5, 6, 7):
            with pytest.raises(OSError):
                grown_backend(steps).save(path)
    assert identity(Backend.load(path, CONFIG))[0] == 4
    assert not [n for n in files_in(tmp_path) if n.endswith(".tmp")]


def test_stray_temporaries_are_removed_and_only_ours(tmp_path):
    path = tmp_path / "graph.g2o"
    grown_backend(3).save(path)
    grown_backend(4).save(path)
    ours = ["graph.g2o.ab_c12x.tmp", "graph.g2o.json.k2j4l5.tmp", "graph.g2o.prev.4242.link.tmp",
            "graph.g2o.prev.json.77.link.tmp"]
    theirs = ["other.g2o.abc.tmp", "graph.g2o.keep", "graph.g2o.tmp"]
    for name in ours + theirs:
        (tmp_path / name).write_text("x")
    removed = persistence.remove_stray_temporaries(path)
    assert sorted(p.name for p in removed) == sorted(ours)
    assert set(theirs) <= set(files_in(tmp_path))
    assert identity(Backend.load(path, CONFIG))[0] == 4


def test_the_previous_pair_is_written_and_resumes(tmp_path, caplog):
    path = tmp_path / "graph.g2o"
    grown_backend(3).save(path)
    assert files_in(tmp_path) == ["graph.g2o", "graph.g2o.json"]
    grown_backend(4).save(path)
    assert files_in(tmp_path) == ["graph.g2o", "graph.g2o.json", "graph.g2o.prev",
                                  "graph.g2o.prev.json"]
    path.write_text(path.read_text() + "\n")  # the current pair no longer matches
    with caplog.at_level(logging.WARNING):
        assert identity(Backend.load(path, CONFIG))[0] == 3
    assert "did not complete" in caplog.text


def test_a_read_error_while_checking_aborts_the_save(tmp_path, monkeypatch):
    """An unreadable current g2o must not be taken for an incomplete pair and overwritten."""
    path = tmp_path / "graph.g2o"
    grown_backend(3).save(path)
    grown_backend(4).save(path)
    injector = FaultInjector(fail_at=1)  # the first call is the check's read
    with pytest.raises(OSError), injector.active():
        grown_backend(5).save(path)
    assert injector.calls == ["read"]
    assert identity(Backend.load(path, CONFIG))[0] == 4


@pytest.mark.parametrize("value", [0.001, 0.5, 0.999])
def test_autosave_period_below_one_second_is_refused(value):
    with pytest.raises(ConfigError, match="autosave_period"):
        BackendConfig(autosave_period=value)
    assert BackendConfig(autosave_period=0.0).autosave_period == 0.0
    assert BackendConfig(autosave_period=1.0).autosave_period == 1.0
