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
from collections import OrderedDict

from prometheus_client import REGISTRY, Counter, start_http_server

HOST = socket.gethostname()
LOG_KEYS_OVERFLOWED = Counter(
    "arcoord_log_keys_overflowed_total",
    "Rate-limited log lines whose key found the key table full (they share one aggregated line)",
)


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

    For bad input from outside (a malformed datagram, a wrong token): one clear line, not a flood. At most
    ``max_keys`` keys are kept (the least recently logged one is forgotten once its interval passed): keys
    beyond them, as from a flood of spoofed source addresses, share one aggregated line per interval.
    """

    MAX_KEYS = 256

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0, max_keys: int = MAX_KEYS):
        self._logger = logger
        self._interval_s = interval_s
        self._max_keys = max_keys
        self._keys: OrderedDict[str, list] = OrderedDict()  # key -> [last logged, suppressed], oldest logged first
        self._overflow = [float("-inf"), 0]  # the aggregated line of keys beyond them: last logged, suppressed
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._keys)

    def warning(self, key: str, message: str, *args) -> bool:
        """Log ``message`` unless ``key`` was logged within the interval; return whether it was logged."""
        now = time.monotonic()
        with self._lock:
            entry = self._keys.get(key)
            if entry is None and len(self._keys) >= self._max_keys:
                self._forget_expired(now)
            if entry is None and len(self._keys) >= self._max_keys:
                LOG_KEYS_OVERFLOWED.inc()
                last, suppressed = self._overflow
                if now - last < self._interval_s:
                    self._overflow[1] += 1
                    return False
                self._overflow = [now, 0]
                message = f"{message} ({suppressed} more lines of other keys suppressed: over {self._max_keys} keys)"
                suppressed = 0
            elif entry is not None and now - entry[0] < self._interval_s:
                entry[1] += 1
                return False
            else:
                suppressed = entry[1] if entry is not None else 0
                self._keys[key] = [now, 0]
                self._keys.move_to_end(key)
        if suppressed:
            message = f"{message} ({suppressed} more like this suppressed)"
        self._logger.warning(message, *args)
        return True

    def _forget_expired(self, now: float) -> None:
        while self._keys:
            oldest = next(iter(self._keys))
            if now - self._keys[oldest][0] < self._interval_s:
                return
            del self._keys[oldest]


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
