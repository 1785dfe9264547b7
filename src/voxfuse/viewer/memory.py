"""Freed memory kept for reuse in a viewer's process (glibc's ``mallopt``).

Every frame allocates its arrays anew (rays, samples, features: tens of MB at 256x256). glibc
returns large freed blocks to the system (blocks above its mmap threshold are unmapped, and a heap
top above its trim threshold is trimmed), so the next frame's arrays fault their pages in again:
about 3100 minor page faults per 256x256 moving frame of the lego field. With an mmap threshold of
32 MB (glibc's upper bound) and a trim threshold of 1 GB they stay in the heap: 50-60 faults a frame,
and the moving frame took 61-87 ms against 67-76 ms (median of 48 frames, four alternating pairs,
one render thread, docs/benchmarks.md). Peak memory is unchanged (the heap holds what the frames
had freed, which they take again); the process just does not shrink between frames.
"""

from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt(3) parameters
MMAP_THRESHOLD = 32 << 20  # bytes: blocks above it are still mapped and unmapped alone
TRIM_THRESHOLD = 1 << 30  # bytes of free heap top glibc keeps instead of returning them


def keep_freed_memory() -> bool:
    """Set the thresholds above for this process; False where the C library is not glibc (then
    nothing changes)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
