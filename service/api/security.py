"""Bearer-token checks: constant-time comparison, refusal without a configured token, and a
limit on repeated failures per client address; and the limit on a request's body, which applies
before any of them.

The client address is the TCP peer's. uvicorn replaces it by the one ``X-Forwarded-For`` names
only for a peer in ``[api] trusted_proxies`` (``service/cli/serve.py``); nothing here reads that
header itself.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from collections import deque

from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: the largest request body, bytes: an override's body (200 characters of reason, each at most
#: 12 bytes as JSON escapes, and a time) needs less than 3 KiB
MAX_BODY_BYTES = 16 * 1024


class AuthLimiter:
    """At most ``per_minute`` failed checks per client address in any 60 s (wall clock).

    It only counts: ``deps.require_token`` lets a right token through from a blocked address
    and refuses the wrong ones, so that a guesser does not lock out the operators behind the
    same address.
    """

    def __init__(self, per_minute: int) -> None:
        self.per_minute = per_minute
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def blocked(self, client: str) -> bool:
        with self._lock:
            times = self._failures.get(client)
            if not times:
                return False
            cutoff = time.monotonic() - 60.0
            while times and times[0] < cutoff:
                times.popleft()
            return len(times) >= self.per_minute

    def failed(self, client: str) -> None:
        with self._lock:
            if len(self._failures) > 10000:  # bounded memory under a flood of addresses
                self._failures.clear()
            self._failures.setdefault(client, deque()).append(time.monotonic())


def token_matches(given: str, expected: str) -> bool:
    """Constant-time comparison of two tokens: the time depends neither on where they differ
    nor on the expected token's length (``compare_digest`` alone returns at once on a length
    mismatch; comparing SHA-256 digests makes both sides 32 bytes). Measured by
    ``benchmarks/bench_token_timing.py``."""
    return hmac.compare_digest(hashlib.sha256(given.encode("utf-8", "surrogatepass")).digest(),
                               hashlib.sha256(expected.encode("utf-8")).digest())


class _TooLarge(Exception):
    """The streamed body passed the limit (raised into the app's ``receive``)."""


class BodyLimit:
    """ASGI middleware: a request body over ``max_bytes`` is answered 413, before any route,
    dependency or token check reads it. A ``Content-Length`` over the limit is refused at once,
    without reading a byte of the body; a chunked body is counted as it arrives and refused
    when it passes the limit. At most ``max_bytes`` of a body are ever held."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await self._refuse(send)
            return
        received = 0
        exceeded = started = replaced = False

        async def limited_receive() -> Message:
            nonlocal received, exceeded
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    exceeded = True
                    raise _TooLarge
            return message

        async def tracked_send(message: Message) -> None:
            nonlocal started, replaced
            if exceeded and not started:  # the app answers its failed read: the 413 instead
                started = replaced = True
                await self._refuse(send)
            if replaced:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracked_send)
        except Exception:  # _TooLarge itself, or what the app made of it
            if not exceeded:
                raise
            if not started:
                await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": f"request body larger than {self.max_bytes} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # the server refuses a malformed one; counting still applies
    return None
