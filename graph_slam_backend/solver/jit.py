"""The one numba decorator of the compiled kernels, with their cache location.

``AVAILABLE`` tells whether numba is importable; without it :func:`jit` returns the function
unchanged (plain Python, used only by the tests of the kernels' logic). With it, every
kernel is compiled lazily with ``cache=True, nogil=True`` (no ``fastmath``, no
``parallel``) into the directory :func:`~graph_slam_backend.solver.kernel_cache.cache_location`
chose.
"""

from __future__ import annotations

from collections.abc import Callable

from graph_slam_backend.solver.kernel_cache import cache_location


def _import_numba():  # noqa: ANN202 - the module or None
    try:
        import numba
    except ImportError:
        return None
    return numba


NUMBA = _import_numba()
AVAILABLE = NUMBA is not None
LOCATION = cache_location()


def jit(fn: Callable) -> Callable:
    """Return ``fn`` compiled lazily by numba, cached in :data:`LOCATION` (as is without numba)."""
    if NUMBA is None:
        return fn
    saved = NUMBA.config.CACHE_DIR
    if LOCATION.numba_cache_dir is not None:
        NUMBA.config.CACHE_DIR = LOCATION.numba_cache_dir  # numba's locator reads it now
    try:
        return NUMBA.njit(cache=LOCATION.directory is not None, nogil=True)(fn)
    finally:
        NUMBA.config.CACHE_DIR = saved


