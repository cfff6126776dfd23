"""``arcoord up``: the whole real-time stack on this machine, until Ctrl-C or SIGTERM.

Runs the Zenoh router and the orchestrator API in this process and the gateway as a child process;
devices registered through the API get their decoder, engines and selector as further child
processes. A gateway that exits is started again on its ports (more than ``GATEWAY_RESTARTS`` exits a minute
end ``up``). Stopping ``up`` stops all of them.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time
from pathlib import Path

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


GATEWAY_RESTARTS = 5  # a gateway that exits more often than this within the window is not started again
GATEWAY_RESTART_WINDOW_S = 60.0


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "up",
        help="run the local stack: Zenoh router, gateway, orchestrator API",
        description="Run the real-time stack on this machine until Ctrl-C: a Zenoh router and the "
        "orchestrator REST API in this process, the gateway as a child process. Devices register at "
        "POST /v1/devices; their services run as child processes with logs under --run-dir. "
        "Port 0 picks a free port. ARCOORD_TOKEN_SECRET (else a random one) and ARCOORD_ADMIN_TOKEN "
        "(else the admin API is open, which only a loopback --host may be) are read from the environment.",
    )
    parser.add_argument("--api-port", type=int, default=7700, help="orchestrator REST API (default 7700)")
    parser.add_argument("--udp-port", type=int, default=7600, help="gateway UDP media port (default 7600)")
    parser.add_argument("--ws-port", type=int, default=7601, help="gateway WebSocket/HTTP port (default 7601)")
    parser.add_argument("--router", default=DEFAULT_ROUTER, help=f"Zenoh router endpoint (default {DEFAULT_ROUTER})")
    parser.add_argument("--host", default="127.0.0.1", help="address the servers bind to (default 127.0.0.1)")
    parser.add_argument("--public-host", default=None, help="address devices are told to reach (default: --host)")
    parser.add_argument("--run-dir", type=Path, default=None, help="log files of every service (default: a temp dir)")
    parser.add_argument(
        "--vocabulary", type=Path, default=None, help="ORB vocabulary for the ORB-SLAM3 engines (ARCOORD_VOCABULARY)"
    )
    parser.add_argument(
        "--engines", default=None, help="engine preset of registrations that name none (default orbslam3-mono-inertial)"
    )
    parser.add_argument(
        "--warm-pool", type=int, default=0, metavar="N",
        help="keep N idle, warmed processes of each service of the default pipeline and of a global map, handed to "
        "devices and spaces as they register (ARCOORD_WARM_POOL; default 0: none)",
    )
    parser.add_argument(
        "--bus-tls", action="store_true",
        help="mutual TLS on every bus link, a certificate per service from a CA made under --run-dir/pki "
        "(default: plain TCP on loopback)",
    )
    parser.add_argument(
        "--bus-tenant-routers", action="store_true",
        help="also a router per device pipeline and per space, with access rules for that tenant only "
        "(implies --bus-tls)",
    )
    parser.add_argument("--tls-cert", type=Path, default=None,
                        help="TLS at the edges: the API on HTTPS and the device WebSocket on wss:// with this "
                        "certificate (PEM chain, for --public-host) ...")
    parser.add_argument("--tls-key", type=Path, default=None, help="... and its private key (PEM)")
    parser.add_argument("--tls-ca", type=Path, default=None,
                        help="what signed --tls-cert, for this command's own checks (default: the certificate itself)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from arcoord.orchestrator.stack import LocalStack

    console = Console(soft_wrap=True)  # endpoints stay on one line, also when piped
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stack = LocalStack(
            api_port=args.api_port,
            udp_port=args.udp_port,
            ws_port=args.ws_port,
            router=args.router,
            host=args.host,
            public_host=args.public_host,
            run_dir=args.run_dir,
            token_secret=os.environ.get("ARCOORD_TOKEN_SECRET") or None,
            admin_token=os.environ.get("ARCOORD_ADMIN_TOKEN", ""),
            vocabulary=args.vocabulary,
            default_engines=args.engines,
            warm_pool=args.warm_pool,
            bus_tls=args.bus_tls,
            bus_tenant_routers=args.bus_tenant_routers,
            tls_cert=args.tls_cert,
            tls_key=args.tls_key,
            tls_ca=args.tls_ca,
        )
        with console.status("starting router, gateway and orchestrator"):
            stack.start()
        with stack:
            settings = stack.orchestrator.settings
            console.print(f"[bold]arcoord is up[/bold] (logs in {stack.run_dir})")
            console.print(f"  orchestrator API  {stack.api_url}   (docs {stack.api_url}/docs)")
            console.print(f"  gateway           UDP {stack.public_host}:{stack.udp_port}, WebSocket {stack.ws_url}")
            bus = "mutual TLS" + (", a router per device and space" if stack.bus_tenant_routers else "")
            console.print(f"  Zenoh router      {stack.router_listen} ({bus if stack.bus_tls else 'plain TCP'})")
            if settings.warm_pool:
                console.print(f"  warm pool         {settings.warm_pool} idle of each of "
                              f"{', '.join(stack.orchestrator.backend.pool.services)}")
            if not stack.admin_token:
                console.print("  admin API         open (set ARCOORD_ADMIN_TOKEN to require a bearer token)")
            if settings.vocabulary is None:
                console.print(
                    "  [yellow]no ORB vocabulary[/yellow]: ORB-SLAM3 presets will be refused; pass --vocabulary "
                    '(arcoord vocab build --rendered 240 --out FILE.txt), or register with engines "none"'
                )
            console.print("Ctrl-C stops everything.")
            exits: list[float] = []
            while not stop.wait(1.0):
                code = stack.gateway.poll() if stack.gateway is not None else None
                if code is None:
                    continue
                now = time.monotonic()
                exits = [t for t in exits if now - t < GATEWAY_RESTART_WINDOW_S] + [now]
                tail = f"its log ({stack.gateway.log_path}) ends:\n{stack.gateway.log_tail()}"
                if len(exits) > GATEWAY_RESTARTS:
                    console.print(f"[red]the gateway exited with code {code}[/red], {len(exits)} times within "
                                  f"{GATEWAY_RESTART_WINDOW_S:.0f} s; {tail}")  # fmt: skip
                    return 1
                # on the same ports: devices reconnect (a fresh hello, new connection keys) and go on streaming
                console.print(f"[yellow]the gateway exited with code {code}[/yellow]; starting it again. {tail}")
                stack.start_gateway()
                console.print(f"  gateway           started again (pid {stack.gateway.pid})")
            console.print("stopping ...")
        console.print("stopped")
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
