"""``python -m arcoord.decoder``: the decoder of one device, configured by ``ARCOORD_*`` variables."""

from __future__ import annotations

import sys

from arcoord.common.errors import ArcoordError
from arcoord.common.settings import load_settings


def run() -> int:
    from arcoord.decoder.service import main
    from arcoord.decoder.settings import DecoderSettings

    try:
        main(load_settings(DecoderSettings))
    except ArcoordError as exc:
        print(f"arcoord.decoder: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run())
