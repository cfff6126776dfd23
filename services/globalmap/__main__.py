"""``python -m arcoord.globalmap``: the global map of one space, configured by ``ARCOORD_*`` variables."""

from __future__ import annotations

import sys

from arcoord.common.service import entry_point


def run() -> int:
    from functools import partial

    from arcoord.common.heap import map_large_blocks

    # verification, triangulation and the index's merges free arrays of megabytes every few seconds: carved from the
    # heaps (glibc's default once one such block was freed) they fragment them, and the map's memory creeps
    map_large_blocks()

    from arcoord.globalmap.service import GlobalMapServicer, main
    from arcoord.globalmap.settings import GlobalMapSettings

    # on the control server from the start, idle or not; an idle global map's warming is its imports (most of its start)
    servicer = GlobalMapServicer()
    return entry_point("arcoord.globalmap", partial(main, servicer=servicer), GlobalMapSettings,
                       servicers=[servicer.add_to])


if __name__ == "__main__":
    sys.exit(run())
