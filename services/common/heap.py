"""Giving freed native memory back to the system.

glibc keeps the pages of freed blocks mapped until the top of a heap is free, so a service whose native
libraries (gtsam's iSAM2 rebuilt after every fold) free large structures piecemeal holds on to memory it no
longer uses; ``malloc_trim`` returns every whole free page of every arena. glibc also raises its mmap threshold
to the largest block freed so far (up to 32 MiB), after which large short-lived arrays are carved from the heaps
and fragment them; ``map_large_blocks`` fixes the threshold. Elsewhere (musl, macOS) both do nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter (malloc.h)


@functools.cache
def _libc_function(name: str):
    library = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(library), name) if library else None
    except (OSError, AttributeError):
        return None


def release_free_memory() -> bool:
    """Return the free pages of the process's heaps to the system; whether anything was returned."""
    trim = _libc_function("malloc_trim")
    return bool(trim(0)) if trim is not None else False


def map_large_blocks(threshold_bytes: int = 128 * 1024) -> bool:
    """Serve every block of ``threshold_bytes`` or more by a mapping of its own, unmapped when it is freed, for
    the rest of the process's life; whether the allocator took the setting."""
    mallopt = _libc_function("mallopt")
    return bool(mallopt(M_MMAP_THRESHOLD, int(threshold_bytes))) if mallopt is not None else False
