"""``python -m arcoord.globalmap``: the global map of one space, configured by ``ARCOORD_*`` variables."""

from __future__ import annotations

import sys

from arcoord.common.service import entry_point


def run() -> int:
    from arcoord.globalmap.service import main
    from arcoord.globalmap.settings import GlobalMapSettings

    return entry_point("arcoord.globalmap", main, GlobalMapSettings)


if __name__ == "__main__":
    sys.exit(run())
