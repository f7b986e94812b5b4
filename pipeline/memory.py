"""Keep freed memory in the process for the next step; the size of the RAM.

A step allocates and frees tens of MB of numpy temporaries. By default glibc hands large freed
blocks back to the kernel, so the next step faults fresh zeroed pages in again: ~10 000 page
faults per step at 100k particles, 15-20 % of its time on this machine. Fixing the mmap
threshold at its maximum and raising the trim threshold keeps those blocks in the heap for
reuse; the process holds its peak footprint instead of shrinking between steps.

Nothing here imports more than the standard library: the viewer asks for the RAM's size too.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform

_M_TRIM_THRESHOLD = -1  # mallopt parameter numbers from glibc's malloc.h
_M_MMAP_THRESHOLD = -3
#: Blocks up to this size come from the reusable heap (glibc's largest allowed value).
MMAP_THRESHOLD = 32 * 1024**2
#: Free heap above this size is returned to the kernel.
TRIM_THRESHOLD = 1024**3


@functools.cache
def retain_freed_memory() -> bool:
    """Tune glibc's allocator once per process; False where there is no glibc (macOS, musl)."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL("libc.so.6")
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) and libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))


def total_memory() -> int:
    """Bytes of RAM on this machine."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 16 << 30
