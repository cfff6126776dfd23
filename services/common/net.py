"""Small network helpers shared by services and tests."""

from __future__ import annotations

import socket


def bind_socket(kind: int, host: str, port: int) -> socket.socket:
    """A socket of ``kind`` (SOCK_STREAM or SOCK_DGRAM) bound to ``host:port`` (IPv6 when the host has a ':');
    TCP sockets reuse the address. ``OSError`` when it cannot bind (the socket is closed)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind)
    try:
        if kind == socket.SOCK_STREAM:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def free_port(kind: str = "tcp", host: str = "127.0.0.1") -> int:
    """A port on ``host`` that was free a moment ago (``kind`` tcp or udp); racy by nature, for local runs."""
    sock_type = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, sock_type) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]
