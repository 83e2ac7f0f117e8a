"""ASGI middleware: request ids, access metrics and security headers, and the request body's
size limit and deadline.

uvicorn bounds the header block (``h11_max_incomplete_event_size``) and idle keep-alive
connections (``timeout_keep_alive``) but has no timeout for reading a body: a client that sends
``Content-Length: 1000000`` and then one byte a minute would hold a connection and a request
task for ever. :class:`BodyDeadlineMiddleware` gives the whole body one deadline.
"""

from __future__ import annotations

import asyncio
import re
import time
import uuid
from collections.abc import Mapping
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.metrics import ServiceMetrics
from service.problems import (
    PROBLEM_JSON,
    HeadersTooLargeError,
    PayloadTooLargeError,
    Problem,
    RequestTimeoutError,
    problem_for,
    problem_json_bytes,
)

#: The API's own default policy for every response that sets none: nothing may be loaded or
#: framed (JSON needs neither). The HTML pages (docs, report) set their own, as strict as they
#: can be.
API_CSP = "default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"

_SAFE_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")


class _BodyTooLargeError(Exception):
    pass


async def send_problem_and_close(problem: Problem, scope: Scope, send: Send) -> None:
    """A problem+json answer from outside FastAPI, closing the connection (the rest of the
    request body is never read)."""
    body = problem_json_bytes(problem, scope.get("path"))
    await send(
        {
            "type": "http.response.start",
            "status": problem.status,
            "headers": [
                (b"content-type", PROBLEM_JSON.encode()),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class _BodyTimeoutError(Exception):
    pass


class BodyDeadlineMiddleware:
    """The whole request body must arrive within ``seconds`` of the request: else 408.

    The clock starts when the request reaches the app (its headers are complete); every
    ``receive()`` of a body chunk waits at most until the deadline. Receives after the last
    chunk (the app listening for a disconnect) are not limited.
    """

    def __init__(self, app: ASGIApp, seconds: float) -> None:
        self.app, self.seconds = app, seconds

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        deadline = time.monotonic() + self.seconds
        body_done = False
        started = False

        async def timed_receive() -> Message:
            nonlocal body_done
            if body_done:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise _BodyTimeoutError from None
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, timed_receive, tracking_send)
        except _BodyTimeoutError:
            if not started:
                await send_problem_and_close(
                    problem_for(RequestTimeoutError(self.seconds)), scope, send
                )


class HeaderLimitMiddleware:
    """Refuse a request whose request line and headers exceed ``max_bytes`` with 431.

    uvicorn's h11 limit (the same number) bounds only a header block that is still
    incomplete; one that arrives whole in a single read passes it. This bound is exact."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            size = len(scope.get("raw_path") or b"") + len(scope.get("query_string", b""))
            size += sum(len(k) + len(v) + 4 for k, v in scope.get("headers", ()))
            if size > self.max_bytes:
                await send_problem_and_close(
                    problem_for(HeadersTooLargeError(self.max_bytes)), scope, send
                )
                return
        await self.app(scope, receive, send)


class BodyLimitMiddleware:
    """Refuse bodies over ``max_bytes`` with 413: by Content-Length at once, or while reading.
    ``per_path`` gives some paths (exactly matched) a limit of their own."""

    def __init__(
        self, app: ASGIApp, max_bytes: int, per_path: Mapping[str, int] | None = None
    ) -> None:
        self.app, self.max_bytes = app, max_bytes
        self.per_path = dict(per_path or {})

    async def _reject(self, scope: Scope, send: Send, limit: int) -> None:
        await send_problem_and_close(problem_for(PayloadTooLargeError(limit)), scope, send)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.per_path.get(scope.get("path", ""), self.max_bytes)
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    too_large = int(value) > limit
                except ValueError:
                    too_large = False
                if too_large:
                    await self._reject(scope, send, limit)
                    return
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _BodyTooLargeError
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _BodyTooLargeError:
            if not started:
                await self._reject(scope, send, limit)


#: On every response that does not set its own: no MIME sniffing, no framing, no referrer,
#: resources for this origin only, the API's CSP, and no caching.
_DEFAULT_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"content-security-policy", API_CSP.encode()),
    (b"cache-control", b"no-store"),
)


class RequestContextMiddleware:
    """A request id (``X-Request-ID``, echoed or new), the security headers (a default CSP where
    a response sets none, nosniff, no framing, no referrer), no-store unless a response says
    otherwise, and a request counter by route template (never by raw path, so ids do not
    explode the label set)."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers", ())).get(b"x-request-id", b"").decode("latin-1")
        request_id = given if _SAFE_ID.fullmatch(given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = request_id
        status: dict[str, Any] = {"code": 500}

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                headers.append((b"x-request-id", request_id.encode()))
                headers.extend((k, v) for k, v in _DEFAULT_HEADERS if k not in names)
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_headers)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(
                scope.get("method", ""), template, str(status["code"])
            ).inc()
