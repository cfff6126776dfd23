"""``python -m arcoord.gateway``: settings from the environment, then the gateway until SIGTERM."""

from __future__ import annotations

import sys

from arcoord.common.bus import open_session
from arcoord.common.errors import ArcoordError
from arcoord.common.settings import load_settings
from arcoord.gateway.service import main
from arcoord.gateway.settings import GatewaySettings


def run() -> int:
    try:
        settings = load_settings(GatewaySettings)
        with open_session(settings.bus) as session:
            main(settings, session)
    except ArcoordError as exc:
        print(f"arcoord.gateway: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run())
