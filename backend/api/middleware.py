"""ASGI middleware of the clinical API: the client address behind a configured proxy, request bodies
bounded before they are parsed, and the headers every API answer carries.

* Proxies: ``X-Forwarded-For`` is believed only from the addresses in ``trusted_proxies`` (uvicorn's
  ``ProxyHeadersMiddleware``, run here, inside the app, with that list; the server itself never reads the
  header, see ``backend.app.run_server``). With no proxy configured the client is the TCP peer.
* Bodies: a request whose ``Content-Length`` is above ``max_body_bytes`` answers 413 without its body
  being read; a body sent without a length (chunked) is read up to the limit and answers 413 past it.
  The e-stop (``POST /api/engine/estop``) is exempt: it is never refused (STOP-1) and reads at most
  1 KiB of its body itself. A stop (``POST /api/engine/stop``) with a body above the limit is not refused
  either: it runs as if no body was sent (the default reason).
* Headers: every ``/api`` answer carries ``Cache-Control: no-store`` (patient data is not kept by
  browsers or proxies) and ``X-Content-Type-Options: nosniff``, unless the route set its own.
"""

from __future__ import annotations

import json
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

#: Routes whose body is read by the route itself, bounded, and that are never refused.
BODY_EXEMPT = frozenset({"/api/engine/estop"})
#: Routes that are never refused for their body either: one above the limit is dropped unread, and the
#: route runs as if none was sent (a stop with its default reason, STOP-1).
BODY_DROPPED = frozenset({"/api/engine/stop"})
API_HEADERS = ((b"cache-control", b"no-store"), (b"x-content-type-options", b"nosniff"))


class _TooLarge(Exception):
    pass


def problem_bytes(status: int, title: str, detail: str, **extra: Any) -> bytes:
    """An RFC 9457 problem body (``backend.api.errors`` builds the same shape for the routes)."""
    return json.dumps(
        {"type": "about:blank", "title": title, "status": status, "detail": detail, **extra}
    ).encode()


async def _send_problem(send: Send, status: int, title: str, detail: str) -> None:
    body = problem_bytes(status, title, detail)
    headers = [
        (b"content-type", b"application/problem+json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
        *API_HEADERS,
    ]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """413 for a request body above ``max_bytes``, decided before the route parses it."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in BODY_EXEMPT:
            return await self.app(scope, receive, send)
        length = None
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    return await _send_problem(send, 400, "Bad Request", "Content-Length is not a number")
        too_large = f"the request body is larger than {self.max_bytes} bytes"
        if length is not None and length <= self.max_bytes:
            return await self.app(scope, receive, send)
        dropped = scope["path"] in BODY_DROPPED and scope["method"] == "POST"
        if length is not None:
            if dropped:
                return await self._without_body(scope, send)
            return await _send_problem(send, 413, "Content Too Large", too_large)
        if scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            return await self.app(scope, receive, send)
        # no length given: count what arrives, and refuse past the limit before the route sees it all
        messages: list[Message] = []
        seen = 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                if dropped:
                    return await self._without_body(scope, send)
                return await _send_problem(send, 413, "Content Too Large", too_large)
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _without_body(self, scope: Scope, send: Send) -> None:
        """Run the route with no body at all (its length header dropped too); the unread body is not read."""
        headers = [(k, v) for k, v in scope["headers"] if k not in (b"content-length", b"transfer-encoding")]
        sent = False

        async def empty() -> Message:
            nonlocal sent
            if sent:
                return {"type": "http.disconnect"}
            sent = True
            return {"type": "http.request", "body": b"", "more_body": False}

        await self.app({**scope, "headers": headers}, empty, send)


class ApiHeaders:
    """``Cache-Control: no-store`` and ``X-Content-Type-Options: nosniff`` on every ``/api`` answer."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/api"):
            return await self.app(scope, receive, send)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                have = {name.lower() for name, _ in headers}
                headers.extend(h for h in API_HEADERS if h[0] not in have)
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def install(app: Any, settings: Any) -> None:
    """Add the middleware (outermost last: the proxy rewrite runs first, then the headers, the limit) and
    the error handlers (``backend.api.errors``: one problem shape for every error)."""
    from backend.api import contract, errors

    errors.install(app)
    contract.install(app)
    app.add_middleware(BodyLimit, max_bytes=int(getattr(settings, "max_body_bytes", 1_048_576)))
    app.add_middleware(ApiHeaders)
    proxies = list(getattr(settings, "trusted_proxies", ()) or ())
    if proxies:
        app.add_middleware(ProxyHeadersMiddleware, trusted_hosts=proxies)
