"""Keep freed large buffers in the process instead of returning them to the OS (glibc only).

A panorama allocates and frees a few hundred MB of numpy temporaries of 5-30 MB each. With glibc's default
policy many of those come from fresh ``mmap`` pages or a trimmed heap, so every panorama pays page faults
and kernel page zeroing again: on the 2-core dev machine that was ~0.11 s of system time per 1920x480
panorama on top of ~0.25 s of user time (kitti-odom04, 3 M points). Serving allocations up to 32 MB (glibc's
maximum mmap threshold) from the heap and never trimming it brings the system time to ~0.01 s; the process
keeps its peak heap (a few hundred MB for one map) instead of handing it back between panoramas.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MAX_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit
_NEVER_TRIM = 2**31 - 1  # mallopt takes an int


@functools.cache
def keep_large_allocations() -> bool:
    """Tune glibc malloc once per process (idempotent); False where there is no glibc (nothing changes)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MAX_MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, _NEVER_TRIM)
    )
