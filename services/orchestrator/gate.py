"""The admin API's gate, an ASGI middleware in front of FastAPI: the bearer token (the admin's, or an application
key's for the one request it may make) is checked before a byte of the body is read, and the body is read,
bounded, before FastAPI parses it.

FastAPI parses and validates a body before it runs a route's dependencies, so without the gate an anonymous
client had a 64 MiB body parsed before its 401, and malformed JSON without a token got 422.
"""

from __future__ import annotations

import hmac
import json
import logging

from prometheus_client import Counter

from arcoord.common.ratelimit import RateLimit
from arcoord.common.telemetry import RateLimitedLog

log = logging.getLogger(__name__)

REFUSED = Counter(
    "arcoord_orchestrator_api_refused_total",
    "Admin API requests refused before their body was parsed (unauthorized, rate_limited, body_too_large, "
    "bad_length)",
    ("reason",),
)
# Paths open without the admin token: operations and the API's description.
OPEN_PATHS = frozenset({"/healthz", "/metrics", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"})


def bearer_token(headers: list[tuple[bytes, bytes]]) -> bytes | None:
    """The token of an ``Authorization: Bearer <token>`` header, or None."""
    for name, value in headers:
        if name.lower() == b"authorization":
            scheme, _, token = value.strip().partition(b" ")
            return token.strip() if scheme.lower() == b"bearer" else None
    return None


def content_length(headers: list[tuple[bytes, bytes]]) -> int | None:
    """The declared Content-Length; -1 when it is not a number, None when there is none."""
    for name, value in headers:
        if name.lower() == b"content-length":
            text = value.strip()
            return int(text) if text.isdigit() and len(text) < 20 else -1
    return None


# The one request an application key may make: register a device (of its space: the route checks).
APP_KEY_REQUEST = ("POST", "/v1/devices")
# What a device's own token may ask: its status (the registration's status_url), /v1/devices/<space>/<device>.
DEVICE_STATUS_PREFIX = "/v1/devices/"


def device_of_status_path(path: str) -> tuple[str, str] | None:
    """(space, device) of a status path, or None."""
    if not path.startswith(DEVICE_STATUS_PREFIX):
        return None
    parts = path[len(DEVICE_STATUS_PREFIX) :].split("/")
    return (parts[0], parts[1]) if len(parts) == 2 and all(parts) else None


class AdminGate:
    """Refuses, before the app sees them: requests to any path but ``OPEN_PATHS`` without ``admin_token`` (401,
    when one is set) and bodies over ``max_body_bytes`` (413, by Content-Length or by the bytes that came).

    ``app_key`` (the text of a bearer token: the live application key it is, or None) admits ``APP_KEY_REQUEST``
    with a key instead of the admin token, at most as often as ``rate`` lets that key (429); the key is handed to
    the route as ``request.state.app_key``. ``device_session`` (a bearer token, space, device: whether it is that
    device's current session) admits a device's GET of its own status with its token."""

    def __init__(self, app, admin_token: str, max_body_bytes: int, app_key=None, rate: RateLimit | None = None,
                 device_session=None):  # fmt: skip
        self.app = app
        self._token = admin_token.encode()
        self._max = int(max_body_bytes)
        self._app_key = app_key
        self._rate = rate
        self._device_session = device_session
        self._warn = RateLimitedLog(log)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = scope.get("headers", [])
        if self._token and scope["path"] not in OPEN_PATHS:
            given = bearer_token(headers) or b""
            if self._own_status(scope, given):
                scope.setdefault("state", {})["device"] = device_of_status_path(scope["path"])
            elif not hmac.compare_digest(given, self._token):
                key = None
                if self._app_key is not None and (scope["method"], scope["path"]) == APP_KEY_REQUEST:
                    key = self._app_key(given.decode("ascii", "replace"))
                if key is None:
                    await self._discard_body(headers, receive)
                    await self._refuse(send, 401, "unauthorized", "admin bearer token (or, to register a device, an "
                                       "application key of its space) required",
                                       [(b"www-authenticate", b"Bearer")])  # fmt: skip
                    return
                if self._rate is not None and not self._rate.take(key.key_id):
                    await self._discard_body(headers, receive)
                    await self._refuse(send, 429, "rate_limited", f"application key {key.key_id}: too many "
                                       "registrations (ARCOORD_APP_KEY_REGISTRATIONS_PER_MINUTE)")  # fmt: skip
                    return
                scope.setdefault("state", {})["app_key"] = key
        declared = content_length(headers)
        if declared is not None and declared < 0:
            await self._refuse(send, 400, "bad_length", "Content-Length is not a number")
            return
        if declared is not None and declared > self._max:
            await self._refuse(send, 413, "body_too_large", self._too_large(f"declared {declared} bytes"))
            return
        body = bytearray()
        while True:  # the body as it streams in (chunked, or longer than declared), never more than the limit
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            if len(body) > self._max:
                await self._refuse(send, 413, "body_too_large", self._too_large(f"over {self._max} bytes sent"))
                return
            if not message.get("more_body", False):
                break
        await self.app(scope, _replay(bytes(body), receive), send)

    async def _discard_body(self, headers, receive) -> None:
        """Read and drop a refused request's body while it stays within the limit (never parsed): a connection closed
        with unread bytes is reset, and the reset can reach the client before its answer does."""
        declared = content_length(headers)
        if declared is not None and not 0 < declared <= self._max:
            return
        seen = 0
        while seen <= self._max:
            message = await receive()
            if message["type"] == "http.disconnect" or not message.get("more_body", False):
                return
            seen += len(message.get("body", b""))

    def _own_status(self, scope, given: bytes) -> bool:
        """Whether the request is a device's GET of its own status with its current session's token."""
        if self._device_session is None or scope["method"] != "GET" or not given:
            return False
        device = device_of_status_path(scope["path"])
        return device is not None and self._device_session(given.decode("ascii", "replace"), *device)

    def _too_large(self, what: str) -> str:
        return f"request body too large ({what}; at most {self._max} bytes, ARCOORD_API_MAX_BODY_BYTES)"

    async def _refuse(self, send, status: int, reason: str, detail: str, headers=()) -> None:
        REFUSED.labels(reason=reason).inc()
        self._warn.warning(reason, "admin API: %d %s", status, detail)
        payload = json.dumps({"detail": detail}).encode()
        response_headers = [
            (b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode()),
            (b"connection", b"close"),  # the body (or its rest) is not read: the connection is not reused
            *headers,
        ]  # fmt: skip
        await send({"type": "http.response.start", "status": status, "headers": response_headers})
        await send({"type": "http.response.body", "body": payload})


def _replay(body: bytes, receive):
    """An ASGI ``receive`` that gives ``body`` whole, then what the client's connection says next."""
    given = False

    async def replay():
        nonlocal given
        if not given:
            given = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
