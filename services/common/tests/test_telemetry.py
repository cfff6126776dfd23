"""Rate-limited log lines: one line per key and interval, and bounded state under a flood of keys."""

from __future__ import annotations

import logging
import sys

from prometheus_client import REGISTRY

from arcoord.common.telemetry import RateLimitedLog


def overflowed() -> float:
    return REGISTRY.get_sample_value("arcoord_log_keys_overflowed_total") or 0.0


def test_one_line_per_key_and_interval_then_a_count_of_the_suppressed(caplog):
    log = RateLimitedLog(logging.getLogger("test.ratelimit"), interval_s=0.0)
    with caplog.at_level(logging.WARNING, "test.ratelimit"):
        assert log.warning("a", "first %d", 1)
        assert log.warning("a", "again %d", 2)  # interval 0: every line
    slow = RateLimitedLog(logging.getLogger("test.ratelimit"), interval_s=3600)
    with caplog.at_level(logging.WARNING, "test.ratelimit"):
        assert slow.warning("b", "bad %s", "x")
        assert not slow.warning("b", "bad %s", "y") and not slow.warning("b", "bad %s", "z")
        assert slow.warning("c", "other")
    assert [r.getMessage() for r in caplog.records] == ["first 1", "again 2", "bad x", "other"]


def test_a_flood_of_distinct_keys_keeps_bounded_state_and_logs_one_aggregated_line(caplog):
    # 100,000 spoofed source addresses: every key used to stay forever (+14 MB) with a line each.
    log = RateLimitedLog(logging.getLogger("test.flood"), interval_s=3600, max_keys=64)
    before = overflowed()
    with caplog.at_level(logging.WARNING, "test.flood"):
        for i in range(100_000):
            log.warning(f"malformed:10.{i >> 16}.{i >> 8 & 255}.{i & 255}:4000", "datagram from source %d", i)
    assert len(log) == 64 and sys.getsizeof(log._keys) < 16_384
    assert len(caplog.records) == 64 + 1  # one line per kept key, then one for all the others
    assert "suppressed: over 64 keys" in caplog.records[-1].getMessage()
    assert overflowed() - before == 100_000 - 64


def test_keys_whose_interval_passed_make_room_for_new_ones(caplog):
    log = RateLimitedLog(logging.getLogger("test.expire"), interval_s=0.0, max_keys=2)
    with caplog.at_level(logging.WARNING, "test.expire"):
        for key in ("a", "b", "c", "d", "a"):
            assert log.warning(key, key)
    assert len(log) <= 2 and [r.getMessage() for r in caplog.records] == ["a", "b", "c", "d", "a"]
