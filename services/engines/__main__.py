"""``python -m arcoord.engines``: the engine preset ``ARCOORD_ENGINE`` for one device, on the bus."""

from __future__ import annotations

import sys

from arcoord.common.service import entry_point


def run() -> int:
    from arcoord.engines.runtime import main, warm
    from arcoord.engines.settings import EngineSettings

    return entry_point("arcoord.engines", main, EngineSettings, warm)


if __name__ == "__main__":
    sys.exit(run())
