"""Token buckets: a burst at once, then a steady rate; what is over it is refused (the caller drops and counts it).

Pure (no clock of their own but ``time.monotonic`` when none is given): the orchestrator bounds each application
key's registrations with ``RateLimit``, the gateway each session's control messages and datagrams with a
``TokenBucket`` of the session's own.
"""

from __future__ import annotations

import time


class TokenBucket:
    """``burst`` tokens at once, refilled at ``rate_hz``; ``take`` spends one, False when there is none."""

    def __init__(self, rate_hz: float, burst: float, now_s: float | None = None):
        self.rate_hz, self.burst = float(rate_hz), float(burst)
        self.tokens = self.burst
        self._at_s = time.monotonic() if now_s is None else now_s

    def take(self, now_s: float | None = None) -> bool:
        now_s = time.monotonic() if now_s is None else now_s
        if now_s > self._at_s:  # a clock read earlier than the last one adds nothing
            self.tokens = min(self.burst, self.tokens + (now_s - self._at_s) * self.rate_hz)
            self._at_s = now_s
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class RateLimit:
    """A token bucket per key: ``burst`` at once, then ``per_minute``."""

    def __init__(self, per_minute: float, burst: int):
        self.per_s, self.burst = per_minute / 60.0, float(burst)
        self._buckets: dict[str, TokenBucket] = {}

    def take(self, key_id: str, now_s: float | None = None) -> bool:
        now_s = time.monotonic() if now_s is None else now_s
        bucket = self._buckets.get(key_id)
        if bucket is None:
            bucket = self._buckets[key_id] = TokenBucket(self.per_s, self.burst, now_s)
        return bucket.take(now_s)

    def forget(self, key_id: str) -> None:
        self._buckets.pop(key_id, None)
