"""Opt-in CPU tuning for low-latency inference.

Each network forward allocates a few MB of intermediate tensors. With glibc's default malloc settings
those large blocks come from fresh mmap'd pages, or are trimmed back to the OS when freed, so every
forward pays thousands of page faults (measured: ~2,300 minor faults and ~3 ms of system time per
batch-1 forward of the default network). `keep_freed_memory` asks malloc to serve such blocks from the
heap and keep freed memory for reuse. It changes the whole process, so it is never called implicitly:
planners and benchmarks call it once at start-up.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# mallopt parameters (malloc.h).
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MAX_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's upper bound on 64-bit systems


def keep_freed_memory(trim_threshold: int = 1 << 30, mmap_threshold: int = MAX_MMAP_THRESHOLD) -> bool:
    """Set glibc malloc's trim and mmap thresholds (bytes). True when applied, False where the C library
    is not glibc (nothing is changed there)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok_mmap = mallopt(M_MMAP_THRESHOLD, min(int(mmap_threshold), MAX_MMAP_THRESHOLD))
    ok_trim = mallopt(M_TRIM_THRESHOLD, int(min(trim_threshold, 2**31 - 1)))
    return bool(ok_mmap and ok_trim)
