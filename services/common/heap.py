"""Giving freed native memory back to the system.

glibc keeps the pages of freed blocks mapped until the top of a heap is free, so a service whose native
libraries (gtsam's iSAM2 rebuilt after every fold) free large structures piecemeal holds on to memory it no
longer uses; ``malloc_trim`` returns every whole free page of every arena. Elsewhere (musl, macOS) it does
nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _trim_function():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None


def release_free_memory() -> bool:
    """Return the free pages of the process's heaps to the system; whether anything was returned."""
    trim = _trim_function()
    return bool(trim(0)) if trim is not None else False
