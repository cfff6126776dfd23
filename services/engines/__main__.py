"""``python -m arcoord.engines``: the engine preset ``ARCOORD_ENGINE`` for one device, on the bus."""

from __future__ import annotations

import sys

from arcoord.common.errors import ArcoordError
from arcoord.common.settings import load_settings


def run() -> int:
    from arcoord.engines.runtime import main
    from arcoord.engines.settings import EngineSettings

    try:
        main(load_settings(EngineSettings))
    except ArcoordError as exc:
        print(f"arcoord.engines: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run())
