"""``python -m arcoord.selector``: the selector of one device, configured by ``ARCOORD_*`` variables."""

from __future__ import annotations

import sys

from arcoord.common.service import entry_point


def run() -> int:
    from arcoord.selector.service import main, warm
    from arcoord.selector.settings import SelectorSettings

    return entry_point("arcoord.selector", main, SelectorSettings, warm)


if __name__ == "__main__":
    sys.exit(run())
