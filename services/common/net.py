"""Small network helpers shared by services and tests."""

from __future__ import annotations

import socket


def free_port(kind: str = "tcp", host: str = "127.0.0.1") -> int:
    """A port on ``host`` that was free a moment ago (``kind`` tcp or udp); racy by nature, for local runs."""
    sock_type = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, sock_type) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]
