"""``python -m arcoord.orchestrator``: settings from ``ARCOORD_*`` (ARCOORD_TOKEN_SECRET required), then serve."""

from __future__ import annotations

import sys

from arcoord.common.errors import ArcoordError
from arcoord.common.settings import load_settings
from arcoord.orchestrator.service import main
from arcoord.orchestrator.settings import OrchestratorSettings

if __name__ == "__main__":
    try:
        main(load_settings(OrchestratorSettings))
    except ArcoordError as exc:
        print(f"orchestrator: error: {exc}", file=sys.stderr)
        sys.exit(1)
