"""Freed memory kept for the next allocation instead of handed back to the system at once.

A video's arrays are hundreds of kilobytes, and so is each NumPy temporary made from them. glibc maps a block
that large afresh, or returns the heap's top to the system once a free leaves more than its trim threshold
there; the next block is then new memory, and every page of it faults on first touch. A page fault costs
about 5 microseconds on a virtual machine, so a 0.5 MB temporary costs far more than its arithmetic (130
faults). ``keep_freed_memory`` raises both thresholds, so that the next video's arrays reuse the last one's
pages. The peak stays what it was: the memory kept is memory that was in use.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
MMAP_THRESHOLD = 32 << 20  # glibc's own largest dynamic threshold on 64-bit systems: larger blocks are mapped
TRIM_THRESHOLD = 2 * MMAP_THRESHOLD  # glibc's rule: twice the mmap threshold

_kept = False


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once; its forked children inherit them).
    False where the C library has no ``mallopt`` or refuses (not Linux with glibc): nothing changes."""
    global _kept
    if _kept or not sys.platform.startswith("linux"):
        return _kept
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _kept = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _kept
