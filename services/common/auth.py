"""Device sessions: the token a device shows the gateway and the per-session key of its datagrams.

The orchestrator admits a device and issues a JWT (HS256, secret ``ARCOORD_TOKEN_SECRET``) with the claims
``space``, ``device``, ``sid`` (session id) and ``exp``. The session key is derived, never stored::

    session_key = HMAC-SHA256(secret, b"arcoord-session-key" + sid as 8 bytes big-endian)

so any gateway holding the secret derives it from the token's ``sid``. From protocol version 3 on, each
WebSocket connection seals its datagrams under a key of its own (``connection_key``, HKDF-SHA256 of the session
key with a nonce the gateway's welcome carries), so no datagram of an earlier connection (or of a gateway since
restarted) opens on a later one.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass

import jwt
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from arcoord.common.errors import AuthError, KeyExprError
from arcoord.common.keys import check_id

ALGORITHM = "HS256"
MIN_SECRET_BYTES = 32  # RFC 7518 3.2: an HS256 key at least as long as the hash
SESSION_KEY_LABEL = b"arcoord-session-key"
CONNECTION_KEY_LABEL = b"arcoord-connection-key"
CONNECTION_NONCE_BYTES = 16
SESSION_ID_BITS = 53  # exact in every JSON number parser (JavaScript's included); the wire field is u64


class TokenRejected(AuthError):
    """A token that does not authenticate; ``reason`` is ``expired``, ``bad_signature`` or ``malformed``."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Claims:
    space: str
    device: str
    sid: int
    expires_at: int  # Unix seconds


@dataclass(frozen=True)
class SessionGrant:
    """What admitting a device creates: the token, its session id and key (the registration reply's core)."""

    token: str
    session_id: int
    session_key: bytes
    expires_at: int  # Unix seconds

    @property
    def session_key_b64(self) -> str:
        return base64.b64encode(self.session_key).decode()


def _secret_bytes(secret: str | bytes) -> bytes:
    key = secret.encode() if isinstance(secret, str) else bytes(secret)
    if len(key) < MIN_SECRET_BYTES:
        raise AuthError(f"the token secret has {len(key)} bytes, at least {MIN_SECRET_BYTES} are needed")
    return key


def new_session_id() -> int:
    """A random session id in [1, 2**53)."""
    return secrets.randbelow((1 << SESSION_ID_BITS) - 1) + 1


def session_key(secret: str | bytes, sid: int) -> bytes:
    """The 32-byte key of session ``sid``'s datagram MACs."""
    if not 0 <= int(sid) < 1 << 64:
        raise AuthError(f"session id {sid} is not a u64")
    return hmac.new(_secret_bytes(secret), SESSION_KEY_LABEL + int(sid).to_bytes(8, "big"), hashlib.sha256).digest()


def new_connection_nonce() -> bytes:
    return secrets.token_bytes(CONNECTION_NONCE_BYTES)


def connection_key(session_key_: bytes, nonce: bytes) -> bytes:
    """The 32-byte ChaCha20-Poly1305 key of one connection's datagrams: HKDF-SHA256 (RFC 5869) of the session key,
    salted with the welcome's nonce, so the device needs nothing beyond its registration."""
    if len(session_key_) != 32 or len(nonce) != CONNECTION_NONCE_BYTES:
        raise AuthError(f"a connection key needs a 32-byte session key and a {CONNECTION_NONCE_BYTES}-byte nonce")
    hkdf = HKDF(algorithm=hashes.SHA256(), length=32, salt=bytes(nonce), info=CONNECTION_KEY_LABEL)
    return hkdf.derive(bytes(session_key_))


def issue_token(secret: str | bytes, space: str, device: str, sid: int, ttl_s: float) -> str:
    try:
        check_id(space, "space")
        check_id(device, "device")
    except KeyExprError as exc:
        raise AuthError(str(exc)) from None
    now = int(time.time())
    claims = {"space": space, "device": device, "sid": int(sid), "iat": now, "exp": now + int(round(ttl_s))}
    return jwt.encode(claims, _secret_bytes(secret), algorithm=ALGORITHM)


def issue_session(secret: str | bytes, space: str, device: str, ttl_s: float = 12 * 3600) -> SessionGrant:
    """A new session id, its token and its key."""
    sid = new_session_id()
    token = issue_token(secret, space, device, sid, ttl_s)
    return SessionGrant(token, sid, session_key(secret, sid), verify_token(secret, token).expires_at)


def verify_token(secret: str | bytes, token: str) -> Claims:
    """The claims of a valid token; ``TokenRejected`` (expired / bad_signature / malformed) otherwise."""
    key = _secret_bytes(secret)
    if not isinstance(token, str) or not token:
        raise TokenRejected("malformed", "token missing or not a string")
    try:
        data = jwt.decode(
            token, key, algorithms=[ALGORITHM], options={"require": ["exp", "sid", "space", "device"]}
        )
    except jwt.ExpiredSignatureError:
        raise TokenRejected("expired", "token expired") from None
    except jwt.InvalidSignatureError:
        raise TokenRejected("bad_signature", "token signature does not verify") from None
    except jwt.PyJWTError as exc:
        raise TokenRejected("malformed", f"token malformed: {exc}") from None
    sid, space, device = data["sid"], data["space"], data["device"]
    if not isinstance(sid, int) or isinstance(sid, bool) or not 0 < sid < 1 << 64:
        raise TokenRejected("malformed", f"token malformed: sid {sid!r} is not a u64")
    try:
        check_id(space, "space")
        check_id(device, "device")
    except KeyExprError as exc:
        raise TokenRejected("malformed", f"token malformed: {exc}") from None
    return Claims(space, device, sid, int(data["exp"]))
