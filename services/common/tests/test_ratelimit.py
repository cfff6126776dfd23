"""Token buckets: a burst at once, then the rate; keyed buckets independent of each other."""

from __future__ import annotations

from arcoord.common.ratelimit import RateLimit, TokenBucket


def test_a_bucket_gives_its_burst_then_its_rate_and_never_more_than_its_burst():
    bucket = TokenBucket(rate_hz=10.0, burst=3, now_s=0.0)
    assert [bucket.take(0.0) for _ in range(4)] == [True, True, True, False]
    assert not bucket.take(0.05) and bucket.take(0.1) and not bucket.take(0.1)  # one per 100 ms
    assert sum(bucket.take(100.0) for _ in range(10)) == 3  # a long pause refills the burst, not more
    assert not bucket.take(50.0) and not bucket.take(100.05)  # an earlier clock read adds nothing, now or later


def test_a_rate_limit_keeps_one_bucket_per_key():
    rate = RateLimit(per_minute=60.0, burst=2)
    assert [rate.take("k", now_s=0.0) for _ in range(3)] == [True, True, False]
    assert rate.take("other", now_s=0.0)
    assert not rate.take("k", now_s=0.5) and rate.take("k", now_s=1.6)
    rate.forget("k")
    assert rate.take("k", now_s=1.6)  # a forgotten key starts with a full bucket
