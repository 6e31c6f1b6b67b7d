"""Allocation tuning for batch assembly.

A collated UniTraj batch is large (a ``[64, 768, 20, 29]`` float32 map tensor alone is 114 MB).
glibc serves allocations that big with fresh ``mmap`` pages and unmaps them on free, so every
batch pays for page faults on memory it just released (measured: 496 vs 778 samples/s at the
``unitraj-mtr`` size, one process on shared nuScenes scenes). Raising glibc's
mmap and trim thresholds lets freed batch memory be reused.

:func:`reuse_freed_memory` does that once per process (``mallopt``); it is a no-op off glibc and
when ``APEKIT_NO_MALLOPT=1`` is set.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_done = False


def reuse_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Keep freed allocations below ``threshold_bytes`` in the heap for reuse. Returns True if applied."""
    global _done
    if _done:
        return True
    if os.environ.get("APEKIT_NO_MALLOPT", "").strip() not in ("", "0"):
        return False
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = bool(mallopt(_M_MMAP_THRESHOLD, int(threshold_bytes))) and bool(mallopt(_M_TRIM_THRESHOLD, (1 << 31) - 1))
    _done = ok
    return ok
