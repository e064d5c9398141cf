"""Freed memory kept for reuse in a process that builds shards: glibc malloc's two thresholds fixed.

A shard worker allocates the same large arrays frame after frame (a KITTI scan's (8, N) float64
projection is 7.7 MB). By default glibc serves an allocation above its mmap threshold (128 kB, then
raised to the largest block freed so far) with a fresh mapping, and gives freed memory at the top
of its heap back to the kernel once more than its trim threshold (twice the mmap threshold) is
free. Either way the next frame's arrays arrive as new pages, which the kernel zeroes and maps one
4 kB fault at a time: 300-400 faults and about 1.1 ms of kernel time a KITTI frame, measured with
getrusage over 256 frames (`make bench`'s real set), against about 10 with both thresholds fixed
high. Two workers fault side by side, so it costs them more than one.

Fixed thresholds only change where glibc takes memory from; the process's peak stays what its
largest frame needs (`make bench` peak memory). Elsewhere (macOS, musl) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

#: mallopt parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Allocations up to this size come from the heap, where freed blocks are reused: above a frame's
#: largest array, and at glibc's own ceiling for the dynamic threshold on 64-bit systems.
MMAP_THRESHOLD_BYTES = 32 << 20
#: Free memory at the top of the heap kept rather than returned to the kernel.
TRIM_THRESHOLD_BYTES = 256 << 20

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Fix glibc's mmap and trim thresholds for this process (once; later calls are free);
    returns whether they are set (False where the C library is not glibc)."""
    global _applied
    if _applied is None:
        _applied = _set_thresholds()
    return _applied


def _set_thresholds() -> bool:
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    set_mmap = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    set_trim = libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    return bool(set_mmap and set_trim)
