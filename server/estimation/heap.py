"""The heap the pose pipeline's temporaries come from (issue 27): glibc's malloc pinned at the
thresholds its own dynamic rule ends at, so that a freed temporary's pages are reused by the
next estimate instead of being given back to the kernel and faulted in again.

Why: an estimate allocates and frees hundreds of arrays of 0.1-5 MB (depth maps, masks,
gathers, clouds). glibc serves a block above its mmap threshold (128 KiB at first) with a
fresh ``mmap`` and unmaps it on free; it raises the threshold towards 32 MiB only when such a
block is freed, and trims the heap's top above twice that. Every fresh page costs a fault,
and under a virtual machine a fault is slow: on the 2-core VM a warm ``pca+icp`` estimate at
the full preset took 79-116 ms of CPU time as it was against 65-74 ms with the thresholds
pinned (``M_MMAP_THRESHOLD`` 32 MiB, ``M_TRIM_THRESHOLD`` 64 MiB; the same estimates, bit for
bit: only where the memory comes from changes). A volume (184 MB at the full preset) still
gets its own mapping and goes back on free; at most ``TRIM_BYTES`` of freed heap is kept.

Process-wide and once: ``PoseEstimator`` calls ``keep_freed_memory`` (every caller of the
pipeline makes one). Elsewhere than glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import threading

__all__ = ["MMAP_BYTES", "TRIM_BYTES", "keep_freed_memory"]

#: Blocks at least this large get their own mapping (glibc's dynamic maximum on 64 bits).
MMAP_BYTES = 32 << 20
#: Freed memory at the heap's top beyond this goes back to the kernel (twice the above, as
#: glibc's dynamic rule sets it).
TRIM_BYTES = 64 << 20
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_lock = threading.Lock()
_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Pin glibc's mmap and trim thresholds (once per process); whether they are pinned."""
    global _applied
    with _lock:
        if _applied is None:
            _applied = _mallopt()
        return _applied


def _mallopt() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # no glibc (musl has no mallopt to speak of)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success; glibc refuses an mmap threshold above its maximum.
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_BYTES)
    )
