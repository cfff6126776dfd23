"""When and how soon a device reconnects to its gateway (PROTOCOL.md section 7): pure parts, no sockets.

A close the gateway means as final (the token refused or revoked, another connection of the device took over,
no protocol in common, a message the gateway cannot take) ends the session: reconnecting would only repeat it,
or fight the newer connection. Every other end (a restart's 1012, a lost connection, a silent gateway, a new
local address) is retried with a capped, jittered exponential backoff: jitter spreads a restarted gateway's
returning devices over time, the cap keeps a device's outage within about a second of the gateway's return.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

# WebSocket close codes after which the device must not reconnect on its own, and why
FINAL_CLOSES = {
    4401: "the token does not verify, expired or was revoked: register again",
    4406: "the gateway speaks none of the offered protocol versions",
    4409: "a newer connection of this device took over",
    1003: "the gateway refused a binary message",
    1008: "the gateway refused a message nested too deeply",
    1009: "the gateway refused a message over its size limit",
}


def is_final(code: int | None) -> bool:
    """Whether a close with ``code`` (None: no close frame, the connection was lost or given up) ends the session."""
    return code in FINAL_CLOSES


@dataclass(frozen=True)
class Backoff:
    """Delays before reconnect attempts: ``initial_s * factor ** attempt``, capped at ``max_s``, each shortened by a
    random fraction of up to ``jitter``."""

    initial_s: float = 0.1
    factor: float = 2.0
    max_s: float = 1.0
    jitter: float = 0.5

    def delay_s(self, attempt: int, uniform: float) -> float:
        """The delay before attempt ``attempt`` (0 first), ``uniform`` a random number in [0, 1)."""
        base_s = min(self.max_s, self.initial_s * self.factor ** min(attempt, 64))
        return base_s * (1.0 - self.jitter * uniform)


def route_address(gateway_addr: tuple) -> str:
    """The local address this host's routing sends datagrams to ``gateway_addr`` from (no packet is sent): it
    changes when the device moves to another network (Wi-Fi to cellular, say)."""
    family = socket.AF_INET6 if ":" in gateway_addr[0] else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as probe:
        probe.connect(gateway_addr)
        return probe.getsockname()[0]
