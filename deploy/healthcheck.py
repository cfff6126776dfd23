"""Container health check of an arcoord service: exit 0 when it is healthy, 1 (and one line on stderr) when not.

    python healthcheck.py grpc                    # per-device services: grpc.health.v1 SERVING on ARCOORD_GRPC_PORT
    python healthcheck.py http ENV_VAR PATH       # HTTP 200 from 127.0.0.1:$ENV_VAR PATH (gateway, orchestrator)

The HTTP check speaks HTTPS when the service serves TLS (ARCOORD_TLS_CERT set), without verifying the certificate:
it names the service's public host, not 127.0.0.1, and the check sends nothing secret (as Kubernetes' probes).

Images copy it to /opt/arcoord/healthcheck.py and name it in their HEALTHCHECK; Kubernetes uses native gRPC and
HTTP probes instead. The gRPC check is the orchestrator's own client (``arcoord.common.control.wait_healthy``).
"""

from __future__ import annotations

import os
import ssl
import sys
import urllib.error
import urllib.request

TIMEOUT_S = 2.0


def check_grpc() -> None:
    from arcoord.common.control import ControlError, wait_healthy
    from arcoord.common.settings import BusSettings

    port = os.environ.get("ARCOORD_GRPC_PORT", "")
    if not port or port == "0":
        raise SystemExit("healthcheck: ARCOORD_GRPC_PORT is not set to a fixed port")
    # on a bus with certificates the control server wants one of its CA: the service's own
    paths = {name: os.environ.get(f"ARCOORD_BUS__{name.upper()}", "") for name in ("tls_ca", "tls_cert", "tls_key")}
    tls = BusSettings(connect="", **paths) if all(paths.values()) else None
    try:
        wait_healthy(f"127.0.0.1:{port}", timeout_s=TIMEOUT_S, tls=tls)
    except ControlError as exc:
        raise SystemExit(f"healthcheck: {exc}") from None


def check_http(port_variable: str, path: str, default_port: str = "") -> None:
    port = os.environ.get(port_variable, default_port)
    if not port:
        raise SystemExit(f"healthcheck: {port_variable} is not set")
    tls = bool(os.environ.get("ARCOORD_TLS_CERT"))
    url = f"{'https' if tls else 'http'}://127.0.0.1:{port}{path}"
    context = ssl._create_unverified_context() if tls else None  # noqa: S323 (see the module)
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S, context=context) as reply:  # noqa: S310 (loopback)
            if reply.status != 200:
                raise SystemExit(f"healthcheck: {url} answered {reply.status}")
    except (urllib.error.URLError, OSError) as exc:
        raise SystemExit(f"healthcheck: {url}: {exc}") from None


def main(argv: list[str]) -> None:
    if argv[:1] == ["grpc"] and len(argv) == 1:
        check_grpc()
    elif argv[:1] == ["http"] and len(argv) in (3, 4):
        check_http(*argv[1:])
    else:
        raise SystemExit("usage: healthcheck.py grpc | http PORT_ENV_VAR PATH [DEFAULT_PORT]")


if __name__ == "__main__":
    main(sys.argv[1:])
