"""``heap``: the freed middle of a fragmented heap goes back to the system; large blocks stay mapped of their own."""

from __future__ import annotations

import os
import subprocess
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


# In a process of its own: the threshold is process-wide and glibc's dynamic one depends on what was freed before.
LARGE_BLOCKS = """
import os, sys
from arcoord.common.heap import map_large_blocks
page = os.sysconf("SC_PAGE_SIZE")
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page
if sys.argv[1] == "fixed":
    assert map_large_blocks()
big = bytearray(8 << 20)
big[::4096] = b"x" * 2048
del big  # a freed 8 MiB mapping: glibc's dynamic threshold rises to it
blocks, small = [], []
for _ in range(64):
    blocks.append(bytearray(1 << 20))
    blocks[-1][::4096] = b"x" * 256  # every page touched
    small.append(bytearray(4096))  # live blocks between the large ones: the heap cannot shrink from its top
before = rss()
del blocks
print((before - rss()) / (64 << 20))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_with_a_fixed_threshold_freed_large_blocks_go_back_at_once():
    def returned_share(mode: str) -> float:
        done = subprocess.run([sys.executable, "-c", LARGE_BLOCKS, mode], capture_output=True, text=True, check=True,
                              env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})  # fmt: skip
        return float(done.stdout)

    assert returned_share("fixed") > 0.9
    assert returned_share("dynamic") < 0.5  # what glibc does by default: the large blocks came from the heap
