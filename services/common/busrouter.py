"""A Zenoh router in a process of its own: a tenant's router (one device pipeline's, or one space's).

    python -m arcoord.common.busrouter CONFIG.json

``CONFIG.json`` is a whole Zenoh configuration (``write_router_config``: listen and upstream endpoints, TLS,
access control), the same file ``zenohd -c`` reads. The router runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

if TYPE_CHECKING:
    from arcoord.common.settings import BusSettings


def router_config(bus: BusSettings, access_control: dict) -> dict:
    """The whole Zenoh configuration of a router for ``bus`` (mode router) with ``access_control``."""
    from arcoord.common.bus import config_entries, nested  # here: the router's own process needs only zenoh (-22 MB)
    if bus.mode != "router":
        raise ValueError(f"a router's settings, not a {bus.mode}'s")
    return nested(config_entries(bus, {"access_control": access_control}))


def write_router_config(path: Path | str, bus: BusSettings, access_control: dict) -> Path:
    """``router_config`` written to ``path``."""
    path = Path(path)
    path.write_text(json.dumps(router_config(bus, access_control), indent=2))
    return path


CONFIG_ENV = "ARCOORD_ROUTER_CONFIG"  # the file, when no argument names it (the orchestrator's children)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args and os.environ.get(CONFIG_ENV):
        args = [os.environ[CONFIG_ENV]]
    if len(args) != 1:
        print(f"usage: python -m arcoord.common.busrouter CONFIG.json (or {CONFIG_ENV}=CONFIG.json)", file=sys.stderr)
        return 2
    try:
        conf = zenoh.Config.from_file(args[0])
        router = zenoh.open(conf)
    except (zenoh.ZError, OSError, ValueError) as exc:
        print(f"arcoord.common.busrouter: error: {args[0]}: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    print(f"arcoord.common.busrouter: router {router.zid()} listening ({args[0]})", flush=True)
    stop.wait()
    router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
