"""The service's heap and the OS (glibc): big temporaries get their own mappings, and
freed heap pages go back.

A long mission allocates O(K) numpy temporaries (the planner's bearing arrays, the
archive's full builds) that grow with the mission: each is a little larger than the
freed one before it, so glibc places it higher on the heap and the freed pages below
stay resident though unused: RSS that grows with the mission while the live heap does
not. :func:`pin_mmap_threshold` sends every allocation
of a megabyte or more to its own mapping; :func:`trim_heap`, called every TRIM_EVERY
updates by :class:`~robustloc.service.core.ServiceCore`, hands the free pages of the
heap back (``malloc_trim``).
"""

from __future__ import annotations

import ctypes

MMAP_THRESHOLD = 1 << 20  # bytes: allocations this large always get their own mapping (glibc)
M_MMAP_THRESHOLD = -3     # mallopt() parameter number (malloc.h)
#: updates between two heap trims (50 s at 20 Hz; a trim walks the whole heap, ``malloc_trim``,
#: so it runs rarely and after the step's outputs; its cost: docs/performance.md)
TRIM_EVERY = 1000


def _libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def pin_mmap_threshold(threshold: int = MMAP_THRESHOLD) -> bool:
    """Fix glibc's mmap threshold so every allocation of ``threshold`` bytes or more (the
    O(K) numpy temporaries of a large graph) gets its own mapping and goes back to the OS
    when freed. By default glibc raises the threshold after the first such free, later
    ones then come from the heap and stay there (``tests/test_service.py`` shows the
    difference; ``python benchmarks/ingest.py`` measures the service's RSS). Process-wide
    and not undone; True if it took (glibc only)."""
    libc = _libc()
    try:
        return bool(libc is not None and libc.mallopt(M_MMAP_THRESHOLD, int(threshold)))
    except AttributeError:
        return False


def trim_heap() -> bool:
    """Give the heap's free pages back to the OS (``malloc_trim(0)``: free pages anywhere in
    the heap, not only at its top); True if glibc released any."""
    libc = _libc()
    try:
        return bool(libc is not None and libc.malloc_trim(0))
    except AttributeError:
        return False
