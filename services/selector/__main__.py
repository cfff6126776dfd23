"""``python -m arcoord.selector``: the selector of one device, configured by ``ARCOORD_*`` variables."""

from __future__ import annotations

import sys

from arcoord.common.errors import ArcoordError
from arcoord.common.settings import load_settings


def run() -> int:
    from arcoord.selector.service import main
    from arcoord.selector.settings import SelectorSettings

    try:
        main(load_settings(SelectorSettings))
    except ArcoordError as exc:
        print(f"arcoord.selector: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run())
