"""Which per-edge kernels the solver uses: numpy (the reference) or the compiled ones.

``GRAPH_SLAM_BACKEND_KERNELS`` chooses, read once per process at the first use:

* ``auto`` (default): the compiled kernels when numba is importable *and* their cache is
  warm (a complete warm-up was recorded for this source and these versions, see
  :mod:`~graph_slam_backend.solver.kernel_cache`), so loading them costs milliseconds; else
  numpy, for the whole process. With a cold cache a background thread compiles the kernels
  into it (one process at a time, under a lock file) for the next process.
* ``numpy``: never the compiled kernels.
* ``numba``: the compiled kernels, compiled in the foreground at the first use when the
  cache is cold; numpy with a warning when numba is not importable.

The choice is made once and kept for the life of the process (:func:`select_kernels`
changes it explicitly, for tests and benchmarks): the two implementations agree to
rounding, not bit for bit, and a process that switched in the middle of a run would not
repeat itself. :func:`prepare_kernels` starts the loading in a background thread ahead of
the first use (a node can call it at start-up; the first use then waits for what is left).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from types import ModuleType

import numpy as np

from graph_slam_backend.solver.kernel_cache import cache_is_warm, cache_location

LOG = logging.getLogger(__name__)

ENV_VARIABLE = "GRAPH_SLAM_BACKEND_KERNELS"
MODES = ("auto", "numpy", "numba")
LOCK_NAME = "graph_slam_backend_kernels.lock"
LOCK_STALE_S = 600.0
"""A compile lock older than this is taken to be left by a process that died."""


@dataclass
class _Choice:
    mode: str = ""
    kernels: ModuleType | None = None
    reason: str = "not decided yet"
    decided: bool = False


_CHOICE = _Choice()
_LOCK = threading.Lock()
_LOADER: threading.Thread | None = None


def requested_mode() -> str:
    """Return the mode named by ``GRAPH_SLAM_BACKEND_KERNELS`` (``auto`` when unset or unknown)."""
    mode = os.environ.get(ENV_VARIABLE, "auto").strip().lower() or "auto"
    if mode not in MODES:
        LOG.warning("%s=%r is not one of %s: using auto", ENV_VARIABLE, mode, "|".join(MODES))
        return "auto"
    return mode


def kernel_floats(x: np.ndarray) -> np.ndarray:
    """Return ``x`` as a writable C-contiguous float64 array: the type the kernels compile for.

    Any other layout (a strided view, a read-only array) would make numba compile another
    specialization in the foreground, which costs seconds.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    return x if x.flags.writeable else x.copy()


def kernel_indices(x: np.ndarray) -> np.ndarray:
    """Return ``x`` as a writable C-contiguous int64 array (see :func:`kernel_floats`)."""
    x = np.ascontiguousarray(x, dtype=np.int64)
    return x if x.flags.writeable else x.copy()


def compiled() -> ModuleType | None:
    """Return the compiled kernel module when it is the one in use, else ``None`` (numpy)."""
    if _CHOICE.decided:
        return _CHOICE.kernels
    loader = _LOADER
    if loader is not None:
        loader.join()
    _decide(requested_mode())
    return _CHOICE.kernels


def active_kernels() -> str:
    """Return ``"numba"`` or ``"numpy"``: the kernels in use (deciding if not yet done)."""
    return "numpy" if compiled() is None else "numba"


def kernel_status() -> dict[str, str]:
    """Return the mode asked for, the kernels in use and why (for logs and bench headers)."""
    active = active_kernels()
    return {"mode": _CHOICE.mode, "active": active, "reason": _CHOICE.reason}


def select_kernels(mode: str) -> str:
    """Decide again with ``mode`` (``auto``, ``numpy`` or ``numba``); return the kernels in use."""
    if mode not in MODES:
        raise ValueError(f"kernel mode {mode!r} is not one of {', '.join(MODES)}")
    with _LOCK:
        _CHOICE.decided = False
    _decide(mode)
    return active_kernels()


@contextmanager
def using_kernels(mode: str) -> Iterator[str]:
    """Run a block with the kernels of ``mode``, then restore the previous choice exactly."""
    compiled()  # decide first, so that there is a choice to restore
    saved = replace(_CHOICE)
    try:
        yield select_kernels(mode)
    finally:
        with _LOCK:
            _CHOICE.mode, _CHOICE.kernels = saved.mode, saved.kernels
            _CHOICE.reason, _CHOICE.decided = saved.reason, saved.decided


def prepare_kernels() -> None:
    """Start deciding (and loading the compiled kernels) in a background thread."""
    global _LOADER
    with _LOCK:
        if _CHOICE.decided or _LOADER is not None:
            return
        _LOADER = threading.Thread(target=_decide, args=(requested_mode(),),
                                   name="graph_slam_backend-kernels", daemon=True)
        _LOADER.start()


def _decide(mode: str) -> None:
    with _LOCK:
        if _CHOICE.decided:
            return
        kernels, reason = _choose(mode)
        _CHOICE.mode, _CHOICE.kernels, _CHOICE.reason = mode, kernels, reason
        _CHOICE.decided = True
    LOG.debug("solver kernels: %s (%s)", "numpy" if kernels is None else "numba", reason)


def _choose(mode: str) -> tuple[ModuleType | None, str]:
    """Return the kernel module to use (or ``None``) and why."""
    if mode == "numpy":
        return None, f"{ENV_VARIABLE}=numpy"
    location = cache_location()
    warm = cache_is_warm(location)
    if mode == "auto" and not warm:
        started = _compile_in_background(location)
        return None, ("numba not installed or its kernel cache is cold"
                      + ("; compiling it in the background for the next process"
                         if started else ""))
    from graph_slam_backend.solver import compiled_kernels

    if not compiled_kernels.AVAILABLE:
        if mode == "numba":
            LOG.warning("%s=numba but numba is not importable: using the numpy kernels",
                        ENV_VARIABLE)
        return None, "numba not importable"
    report = compiled_kernels.warm()
    if report["compiled"] and mode == "auto":
        LOG.info("solver kernels: the warm stamp was stale, compiled %s in %.1f s",
                 ", ".join(report["compiled"]), report["seconds"])
    return compiled_kernels, (f"numba, ready in {report['seconds']:.2f} s "
                              f"({'cache ' + location.origin if warm else 'compiled now'})")


def _compile_in_background(location) -> bool:  # noqa: ANN001 - a CacheLocation
    """Start a daemon thread that warms the cache, unless another process already does."""
    if location.directory is None:
        return False
    import importlib.util

    try:
        if importlib.util.find_spec("numba") is None:
            return False
    except (ImportError, ValueError):  # ValueError: sys.modules["numba"] is None (blocked)
        return False
    lock = location.directory / LOCK_NAME
    try:
        if lock.exists() and time.time() - lock.stat().st_mtime > LOCK_STALE_S:
            lock.unlink(missing_ok=True)
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except OSError:
        return False
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    threading.Thread(target=_warm_and_unlock, args=(lock,), name="graph_slam_backend-jit",
                     daemon=True).start()
    return True


def _warm_and_unlock(lock) -> None:  # noqa: ANN001 - a Path
    try:
        from graph_slam_backend.solver import compiled_kernels

        if compiled_kernels.AVAILABLE:
            report = compiled_kernels.warm()
            LOG.info("solver kernels: compiled into %s in %.1f s (used from the next process on)",
                     report["cache"], report["seconds"])
    except Exception as exc:  # noqa: BLE001 - a failed warm-up leaves numpy in use
        LOG.warning("solver kernels: background compilation failed: %s", exc)
    finally:
        lock.unlink(missing_ok=True)
