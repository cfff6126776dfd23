"""Application keys: a credential per space that registers devices of that space and does nothing else.

Pure (hashlib, secrets): no store, no HTTP. An application embeds its key instead of the admin token, so a
leaked app reveals no other space and cannot list, delete or reconfigure anyone. A key reads
``ak_<key_id>_<secret>``; only the SHA-256 of the secret is kept (the secret is 256 random bits, so a slow hash
would add nothing), and the key is shown once, when it is issued. ``arcoord.common.ratelimit.RateLimit`` bounds
the registrations one key may make (a token bucket).
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import time
from dataclasses import dataclass

from arcoord.common.errors import OrchestratorError

PREFIX = "ak_"
_KEY = re.compile(r"ak_([0-9a-f]{16})_([A-Za-z0-9_-]{43})")


class AppKeyError(OrchestratorError):
    """A malformed application key (it is then simply not one)."""


@dataclass(frozen=True)
class AppKey:
    """An issued key as the store keeps it: no secret, its digest."""

    key_id: str
    space: str
    name: str
    secret_sha256: bytes
    created_at: float  # Unix seconds, to the millisecond


def digest(secret: str) -> bytes:
    return hashlib.sha256(secret.encode()).digest()


def new_app_key(space: str, name: str) -> tuple[AppKey, str]:
    """(the key to keep, the text to give its application once)."""
    key_id, secret = secrets.token_hex(8), secrets.token_urlsafe(32)
    key = AppKey(key_id, space, name, digest(secret), round(time.time() * 1000) / 1000)
    return key, f"{PREFIX}{key_id}_{secret}"


def parse(text: str) -> tuple[str, str]:
    """(key id, secret) of a key's text; ``AppKeyError`` if it is not one."""
    match = _KEY.fullmatch(text)
    if match is None:
        raise AppKeyError("not an application key")
    return match.group(1), match.group(2)


def matches(key: AppKey, secret: str) -> bool:
    return hmac.compare_digest(digest(secret), key.secret_sha256)
