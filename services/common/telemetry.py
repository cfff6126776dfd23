"""Observability shared by every service: logging set-up, rate-limited log lines, Prometheus, trace stamps.

Each service process exposes its metrics on ``/metrics`` (``start_metrics``) from the default
Prometheus registry; metric names start with ``arcoord_``. Trace stamps (``stamp``) append a
``Hop`` with this host's monotonic clock to a message header, so every stage's latency is measurable.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

from prometheus_client import REGISTRY, start_http_server

HOST = socket.gethostname()


def setup_logging(level: str = "INFO") -> None:
    """One line per record, with time, level and logger name (services log, never print)."""
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)


def start_metrics(port: int, host: str = "0.0.0.0"):
    """Serve ``/metrics`` on ``port`` (nothing when 0); return (server, thread) or None."""
    if not port:
        return None
    return start_http_server(port, addr=host)


def stamp(header, service: str, event: str, stamp_ns: int | None = None) -> int:
    """Append a hop (this host's monotonic clock unless ``stamp_ns`` is given) to ``header.trace``."""
    t_ns = time.monotonic_ns() if stamp_ns is None else int(stamp_ns)
    hop = header.trace.add()
    hop.service = service
    hop.event = event
    hop.stamp_ns = t_ns
    hop.host = HOST
    return t_ns


def hop_stamp(header, service: str, event: str) -> int | None:
    """The stamp of the last hop ``service``/``event`` in ``header.trace``, None if absent."""
    for hop in reversed(header.trace):
        if hop.service == service and hop.event == event:
            return int(hop.stamp_ns)
    return None


class RateLimitedLog:
    """Log one line per key at most every ``interval_s``; the next line says how many were suppressed.

    For bad input from outside (a malformed datagram, a wrong token): one clear line, not a flood.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0):
        self._logger = logger
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, message: str, *args) -> bool:
        """Log ``message`` unless ``key`` was logged within the interval; return whether it was logged."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False
            self._last[key] = now
            suppressed = self._suppressed.pop(key, 0)
        if suppressed:
            message = f"{message} ({suppressed} more like this suppressed)"
        self._logger.warning(message, *args)
        return True


def metric_values(registry=REGISTRY, prefix: str = "arcoord_") -> dict[str, float]:
    """Current samples of the registry's ``prefix`` metrics as ``name{label="v"}`` -> value."""
    values: dict[str, float] = {}
    for family in registry.collect():
        for sample in family.samples:
            if not sample.name.startswith(prefix):
                continue
            labels = ",".join(f'{k}="{v}"' for k, v in sorted(sample.labels.items()))
            values[f"{sample.name}{{{labels}}}" if labels else sample.name] = float(sample.value)
    return values
