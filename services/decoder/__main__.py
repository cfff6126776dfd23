"""``python -m arcoord.decoder``: the decoder of one device, configured by ``ARCOORD_*`` variables."""

from __future__ import annotations

import sys

from arcoord.common.service import entry_point


def run() -> int:
    from arcoord.decoder.service import main, warm
    from arcoord.decoder.settings import DecoderSettings

    return entry_point("arcoord.decoder", main, DecoderSettings, warm)


if __name__ == "__main__":
    sys.exit(run())
