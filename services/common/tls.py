"""TLS at the edges: the settings of a server that serves it when given a certificate and its key, and the client
side's trust (a CA file, or the system's).

Servers here are uvicorn's (the orchestrator's admin API, the gateway's WebSocket); clients are httpx and
websockets (the device SDK, the simulator). ``make demo`` serves plain HTTP on loopback: no certificate given.
"""

from __future__ import annotations

import ssl
from pathlib import Path

from arcoord.common.errors import SettingsError


def check_server_files(cert: Path | None, key: Path | None) -> None:
    """``SettingsError`` unless both or neither are given and, given, they load as a certificate and its key."""
    if (cert is None) != (key is None):
        raise SettingsError("ARCOORD_TLS_CERT and ARCOORD_TLS_KEY go together: give both files, or neither")
    if cert is None:
        return
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        context.load_cert_chain(cert, key)
    except FileNotFoundError as exc:
        raise SettingsError(f"TLS: {exc.filename}: no such file") from None
    except (ssl.SSLError, OSError) as exc:  # a key not of the certificate, or not PEM
        raise SettingsError(f"TLS: {cert} and {key} are not a PEM certificate and its private key: {exc}") from None


def uvicorn_options(cert: Path | None, key: Path | None) -> dict:
    """uvicorn.Config's arguments serving TLS with these files (none: plain)."""
    return {"ssl_certfile": str(cert), "ssl_keyfile": str(key)} if cert is not None else {}


def client_context(ca_file: str | Path | None = None) -> ssl.SSLContext:
    """What a client verifies servers by: the certificates of ``ca_file`` only (a private CA), or the system's."""
    try:
        return ssl.create_default_context(cafile=str(ca_file) if ca_file is not None else None)
    except (OSError, ssl.SSLError) as exc:
        raise SettingsError(f"TLS: cannot read the CA file {ca_file}: {exc}") from None
