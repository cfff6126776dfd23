"""``heap.release_free_memory``: the freed middle of a fragmented heap goes back to the system."""

from __future__ import annotations

import os
import sys

import pytest

from arcoord.common.heap import release_free_memory

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim: Linux only")
def test_freed_blocks_between_live_ones_are_returned():
    # 64 KiB blocks stay below glibc's mmap threshold, so they share the heap; freeing every other one leaves
    # holes that no top-of-heap trim reaches, only malloc_trim's walk
    blocks = [bytearray(b"x" * 65536) for _ in range(1000)]
    del blocks[::2]
    before = rss_bytes()
    assert release_free_memory()
    freed = 500 * 65536
    assert before - rss_bytes() > 0.5 * freed, (before, rss_bytes())
    assert len(blocks) == 500 and all(b[0] == ord("x") for b in blocks)  # the live ones are untouched
