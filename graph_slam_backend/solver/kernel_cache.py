"""Where the compiled kernels' JIT cache lives, and the stamp that says it is warm.

numba's ``cache=True`` writes machine code next to the module (``solver/__pycache__``).
On a read-only install (a system ``site-packages``, a colcon ``install/`` tree owned by
another user) that fails, and numba would compile again in every process, which costs
seconds. The scheme, decided here with the standard library only (numba is not imported):

1. ``NUMBA_CACHE_DIR`` set by the user: numba uses it, and so do we;
2. else the package's own ``__pycache__`` when it is writable (a source checkout, ``pip
   install -e``, a venv that ``make`` built);
3. else a per-user directory, ``$XDG_CACHE_HOME/graph_slam_backend/numba`` (default
   ``~/.cache/graph_slam_backend/numba``), handed to numba for our functions only;
4. else nowhere: the kernels can still be compiled per process (``numba`` mode), but the
   automatic mode does not use them (see :mod:`graph_slam_backend.solver.kernel_dispatch`).

Beside the cache, :func:`write_warm_stamp` records, after a complete warm-up, the source
hash of the kernel modules and the numba, llvmlite and Python versions; :func:`cache_is_warm`
compares them without importing numba, so the automatic mode knows before the first use
whether loading the kernels costs milliseconds (cache hits) or seconds (a compilation).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

KERNEL_SOURCE = Path(__file__).with_name("compiled_kernels.py")
KERNEL_SOURCES = tuple(Path(__file__).with_name(name) for name in
                       ("compiled_kernels.py", "compiled_residuals.py", "compiled_tree.py",
                        "front_lapack.py", "jit.py"))
"""The modules whose numba functions the cache holds (their hash is part of the stamp)."""
STAMP_NAME = "graph_slam_backend_kernels.json"


@dataclass(frozen=True)
class CacheLocation:
    """Where the JIT cache goes.

    Attributes
    ----------
    directory : Path or None
        The directory of the numba cache files and the warm stamp; ``None`` when no
        writable place exists (no caching).
    numba_cache_dir : str or None
        The value to give numba's ``config.CACHE_DIR`` while our functions are decorated
        (``None``: numba's own in-tree locator is the one that applies).
    origin : str
        ``"NUMBA_CACHE_DIR"``, ``"package"``, ``"user"`` or ``"none"``.

    """

    directory: Path | None
    numba_cache_dir: str | None
    origin: str


def _writable(directory: Path) -> bool:
    """Tell whether ``directory`` exists or can be made, and takes a temporary file."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=directory).close()
    except OSError:
        return False
    return True


def user_cache_dir() -> Path:
    """Return ``$XDG_CACHE_HOME/graph_slam_backend/numba`` (``~/.cache`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "graph_slam_backend" / "numba"


def cache_location() -> CacheLocation:
    """Return where the kernels' cache goes on this install (see the module docstring)."""
    user_dir = os.environ.get("NUMBA_CACHE_DIR")
    if user_dir:
        path = Path(user_dir)
        return CacheLocation(path if _writable(path) else None, None, "NUMBA_CACHE_DIR")
    in_tree = KERNEL_SOURCE.parent / "__pycache__"
    if _writable(in_tree):
        return CacheLocation(in_tree, None, "package")
    per_user = user_cache_dir()
    if _writable(per_user):
        return CacheLocation(per_user, str(per_user), "user")
    return CacheLocation(None, None, "none")


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def build_identity() -> dict[str, str | None]:
    """Return what a warm cache was built for: kernel source, numba, llvmlite, Python."""
    digest = hashlib.sha256()
    try:
        for path in KERNEL_SOURCES:
            digest.update(path.read_bytes())
        source = digest.hexdigest()
    except OSError:
        source = None
    return {"source_sha256": source, "numba": _version("numba"),
            "llvmlite": _version("llvmlite"), "python": sys.version.split()[0]}


def cache_is_warm(location: CacheLocation | None = None) -> bool:
    """Tell whether a complete warm-up was recorded for this source and these versions."""
    location = location or cache_location()
    if location.directory is None:
        return False
    try:
        recorded = json.loads((location.directory / STAMP_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    identity = build_identity()
    return identity["numba"] is not None and recorded == identity


def write_warm_stamp(location: CacheLocation) -> bool:
    """Record a complete warm-up in ``location`` (atomically); return whether it was written."""
    if location.directory is None:
        return False
    target = location.directory / STAMP_NAME
    try:
        fd, tmp = tempfile.mkstemp(dir=location.directory, prefix=".stamp-")
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            json.dump(build_identity(), out)
        os.replace(tmp, target)
    except OSError:
        return False
    return True
