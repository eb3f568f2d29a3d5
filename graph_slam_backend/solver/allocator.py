"""Keep the solver's large temporary arrays in the heap instead of fresh pages every call.

glibc's ``malloc`` serves every block above its ``mmap`` threshold (128 KiB in a new
process) with a new ``mmap`` and returns it to the system on ``free``, and it trims the top
of the heap once 128 KiB there are free. A batch solve allocates and frees arrays of
megabytes every iteration (numpy temporaries, the values of ``H``, CHOLMOD's copy of the
matrix and its workspace), so in a new process each of them faults in new zeroed pages
and the first ``optimize`` of a process was slower than the second (``bench/README.md``).
glibc raises its threshold by itself after the first such ``free`` of a block, which is
why only a new process paid. :func:`tune_allocator` sets the
threshold to glibc's largest dynamic value (32 MiB) and the trim threshold to 64 MiB at
start-up, so freed blocks are reused at once; a process then keeps at most that much freed
memory in its heap instead of handing it back.

Even reused, the heap's pages are new in a new process, and each 4 KiB page costs a fault on
first touch: the first batch solve of a process faults in its whole working set (tens of
MiB, thousands of faults) where a second one faults almost none. Where the kernel gives
transparent huge pages on request (``/sys/kernel/mm/transparent_hugepage/enabled`` is
``madvise``), :func:`tune_allocator` also keeps :data:`HEAP_RESERVE` at the top of the heap
(glibc's ``M_TOP_PAD``: the heap grows and shrinks by at least that much) and advises the
reserve for huge pages (``madvise(MADV_HUGEPAGE)``, what glibc's own
``glibc.malloc.hugetlb=1`` tunable does, which a running process cannot set), so the
solver's first arrays fault in 2 MiB at a time. Only address space is reserved: a page
counts in the resident set once it is touched, as before. Growth past the reserve gets
ordinary pages. With ``always`` the kernel does this by itself and the reserve is not made;
with ``never`` it cannot be.

Only with glibc, and never over the user's own settings (``MALLOC_MMAP_THRESHOLD_``,
``MALLOC_TRIM_THRESHOLD_``, ``MALLOC_TOP_PAD_`` or ``GLIBC_TUNABLES`` in the environment);
elsewhere it does nothing and says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

#: ``mallopt`` parameters of glibc's ``malloc.h``.
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
MADV_HUGEPAGE = 14  # <linux/mman.h>
HUGE_PAGE = 2 * 1024 * 1024
THP_SETTING = "/sys/kernel/mm/transparent_hugepage/enabled"

MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit
TRIM_THRESHOLD = 64 * 1024 * 1024
HEAP_RESERVE = 128 * 1024 * 1024

_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_",
                  "GLIBC_TUNABLES")

_done: list[str] = []


def _libc():  # noqa: ANN202 - a ctypes library, or None
    """Return glibc (``mallopt``, ``malloc``, ``free``, ``sbrk``, ``madvise`` typed), or None."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallopt.restype = ctypes.c_int
        libc.malloc.argtypes, libc.malloc.restype = [ctypes.c_size_t], ctypes.c_void_p
        libc.free.argtypes, libc.free.restype = [ctypes.c_void_p], None
        libc.sbrk.argtypes, libc.sbrk.restype = [ctypes.c_ssize_t], ctypes.c_void_p
        libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        libc.madvise.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


def transparent_huge_pages() -> str:
    """Return the kernel's transparent huge page mode (``madvise``, ...; ``""`` if unknown)."""
    try:
        with open(THP_SETTING, encoding="ascii") as setting:
            words = setting.read().split()
    except OSError:
        return ""
    chosen = [word[1:-1] for word in words if word.startswith("[")]
    return chosen[0] if chosen else ""


def reserve_huge_heap(libc) -> str:  # noqa: ANN001 - the ctypes library of _libc
    """Keep :data:`HEAP_RESERVE` at the heap's top, advised for huge pages; say what was done.

    Call after the thresholds are set.
    """
    if transparent_huge_pages() != "madvise":
        return ""
    if not libc.mallopt(M_TOP_PAD, HEAP_RESERVE):
        return "; no heap reserve (mallopt refused)"
    # A block under the mmap threshold makes malloc grow the heap by it plus the pad; freed
    # at once, it leaves the pad at the top (a trim keeps M_TOP_PAD bytes there).
    libc.free(libc.malloc(1024 * 1024))
    top, bottom = libc.sbrk(0) or 0, _heap_start()
    start = (max(top - HEAP_RESERVE, bottom) + HUGE_PAGE - 1) // HUGE_PAGE * HUGE_PAGE
    if not bottom or top - start < HUGE_PAGE or libc.madvise(start, top - start,
                                                             MADV_HUGEPAGE) != 0:
        return "; heap reserve not advised for huge pages"
    return f", heap reserve {HEAP_RESERVE >> 20} MiB on huge pages"


def _heap_start() -> int:
    """Return the first address of the process's ``brk`` heap (``/proc/self/maps``), or 0."""
    try:
        with open("/proc/self/maps", encoding="ascii") as maps:
            heaps = [line.split("-", 1)[0] for line in maps if line.rstrip().endswith("[heap]")]
    except OSError:
        return 0
    return int(heaps[0], 16) if heaps else 0


def tune_allocator() -> str:
    """Set glibc's ``mmap`` and trim thresholds and the heap reserve once; say what was done."""
    if _done:
        return _done[0]
    user = [name for name in _USER_SETTINGS if name in os.environ]
    libc = None if user else _libc()
    if user:
        said = f"malloc left as set by {', '.join(user)}"
    elif libc is None:
        said = "malloc thresholds left as they are (not glibc)"
    elif libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) and libc.mallopt(M_TRIM_THRESHOLD,
                                                                         TRIM_THRESHOLD):
        said = (f"malloc: mmap threshold {MMAP_THRESHOLD >> 20} MiB, "
                f"trim threshold {TRIM_THRESHOLD >> 20} MiB{reserve_huge_heap(libc)}")
    else:
        said = "malloc thresholds left as they are (mallopt refused)"
    _done.append(said)
    return said
