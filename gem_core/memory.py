"""Handing freed heap memory back to the operating system: :func:`release_freed_memory` (glibc ``malloc_trim``).

Every inference allocates and frees tens of MB in sizes that vary with the forecast (clouds of different
lengths, from several threads); glibc keeps such freed chunks in its per-thread arenas, so without a trim
the resident size ratchets up with each new high-water mark although nothing is leaked. The dataset reader
trims after its large decodes, gem_node every ``memory_trim_every`` inferences (~3 ms on a 600 MiB process).
"""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import lru_cache

__all__ = ["release_freed_memory"]


@lru_cache(maxsize=1)
def _malloc_trim():  # -> the libc function, or None where there is none (not glibc)
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    return trim


def release_freed_memory() -> None:
    """Hand freed heap pages back to the OS (glibc ``malloc_trim(0)``; a no-op elsewhere)."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
