"""Tokens and session keys: round trip, each way a token fails (with its own reason), key derivation."""

from __future__ import annotations

import hashlib
import hmac
import time

import jwt
import pytest

from arcoord.common import auth
from arcoord.common.errors import AuthError

SECRET = "a-test-secret-that-is-long-enough-for-hs256"


def test_token_round_trip():
    token = auth.issue_token(SECRET, "lab", "phone-1", 12345, ttl_s=60)
    claims = auth.verify_token(SECRET, token)
    assert (claims.space, claims.device, claims.sid) == ("lab", "phone-1", 12345)
    assert abs(claims.expires_at - (time.time() + 60)) < 2


def test_wrong_secret_is_a_bad_signature():
    token = auth.issue_token(SECRET, "lab", "phone-1", 1, ttl_s=60)
    with pytest.raises(auth.TokenRejected, match="signature") as info:
        auth.verify_token(SECRET + "x", token)
    assert info.value.reason == "bad_signature"


def test_expired_token():
    token = auth.issue_token(SECRET, "lab", "phone-1", 1, ttl_s=-5)
    with pytest.raises(auth.TokenRejected, match="expired") as info:
        auth.verify_token(SECRET, token)
    assert info.value.reason == "expired"


# Made at collection, run minutes later in a long session: a day to live, so "expired" never masks the reason.
@pytest.mark.parametrize(
    "token",
    [
        "",
        None,
        "not-a-jwt",
        "a.b.c",
        jwt.encode({"space": "lab", "device": "d", "exp": int(time.time()) + 86400}, SECRET, algorithm="HS256"),
        jwt.encode({"space": "lab", "device": "d", "sid": "7", "exp": int(time.time()) + 86400}, SECRET, "HS256"),
        jwt.encode({"space": "l/x", "device": "d", "sid": 7, "exp": int(time.time()) + 86400}, SECRET, "HS256"),
        jwt.encode({"space": "lab", "device": "d", "sid": 7, "exp": int(time.time()) + 86400}, None, "none"),
    ],
)
def test_malformed_tokens(token):
    with pytest.raises(auth.TokenRejected, match="malformed|missing") as info:
        auth.verify_token(SECRET, token)
    assert info.value.reason == "malformed"


def test_reasons_have_distinct_messages():
    messages = set()
    for token, secret in (
        (auth.issue_token(SECRET, "s", "d", 1, -5), SECRET),
        (auth.issue_token(SECRET, "s", "d", 1, 60), SECRET + "x"),
        ("junk", SECRET),
    ):
        with pytest.raises(auth.TokenRejected) as info:
            auth.verify_token(secret, token)
        messages.add(str(info.value).split(":")[0])
    assert len(messages) == 3


def test_session_key_is_the_documented_hmac():
    key = auth.session_key(SECRET, 0xABCDEF)
    expected = hmac.new(SECRET.encode(), b"arcoord-session-key" + (0xABCDEF).to_bytes(8, "big"), hashlib.sha256)
    assert key == expected.digest() and len(key) == 32
    assert auth.session_key(SECRET, 0xABCDEF + 1) != key
    assert auth.session_key(SECRET + "y", 0xABCDEF) != key


def test_short_secrets_are_refused():
    with pytest.raises(AuthError, match="at least 32"):
        auth.issue_token("short", "s", "d", 1, 60)
    with pytest.raises(AuthError, match="at least 32"):
        auth.session_key(b"short", 1)


def test_session_ids_are_json_safe_and_distinct():
    ids = {auth.new_session_id() for _ in range(1000)}
    assert len(ids) == 1000 and all(0 < i < 2**53 for i in ids)


def test_issue_session_is_consistent():
    grant = auth.issue_session(SECRET, "lab", "phone-2", ttl_s=120)
    claims = auth.verify_token(SECRET, grant.token)
    assert claims.sid == grant.session_id and claims.expires_at == grant.expires_at
    assert grant.session_key == auth.session_key(SECRET, grant.session_id)
    import base64

    assert base64.b64decode(grant.session_key_b64) == grant.session_key
