"""Request body cap (413), a deadline on reading it (408), a bound on requests in flight (below
the database pool), and each request's route, status and duration for GET /metrics.

Starlette does not limit bodies, so we do (413 past the limit).

The body is read up front, up to the cap, whether or not it declares a length (chunked uploads
too); bodies are small by design, so buffering them costs nothing. It is read *outside* the
in-flight bound (BodyLimit is the outer middleware, app.main): a client that trickles its body
holds a connection, never one of the slots that requests with their body in hand wait for, and
a body not all there within `timeout_s` is answered 408 and its connection closed. So clients
without a key, sending a byte every 20 s, cannot lock out those that have one (docs/reliability.md).

A refused body is drained (read and dropped, up to `drain_bytes`, 1 MiB or 16 caps) before the 413
is sent with `Connection: close`. Closing a socket with unread data makes the kernel send a reset,
and a client that writes its whole body before reading (Python's urllib, curl without
Expect) then sees ECONNRESET or a broken pipe instead of the 413. Past `drain_bytes` the
connection is closed at once: a client streaming megabytes at a 64 KiB API gets the reset.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from collections.abc import Callable
from typing import Any

from fastapi.routing import iter_route_contexts
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.http_errors import PROBLEM_MEDIA_TYPE, problem_body


class BodyLimit:
    def __init__(
        self,
        app: ASGIApp,
        max_bytes: int,
        drain_bytes: int | None = None,
        timeout_s: float = 30.0,
    ) -> None:
        self.app, self.max_bytes, self.timeout_s = app, max_bytes, timeout_s
        self.drain_bytes = drain_bytes if drain_bytes is not None else max(1 << 20, 16 * max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, receive, send, drain=int(declared) <= self.drain_bytes)
            return
        messages: list[Message] = []
        size = 0
        deadline = asyncio.get_running_loop().time() + self.timeout_s
        while True:
            left = deadline - asyncio.get_running_loop().time()
            try:
                message = await asyncio.wait_for(receive(), max(left, 0.0))
            except TimeoutError:
                await _answer(
                    scope,
                    send,
                    408,
                    f"the request body did not arrive within {self.timeout_s:g} s "
                    "(COGRL_BODY_TIMEOUT_S)",
                    close=True,
                )
                return
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > self.max_bytes:
                await self._refuse(
                    scope, receive, send, drain=message.get("more_body", False), drained=size
                )
                return
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _refuse(
        self, scope: Scope, receive: Receive, send: Send, drain: bool, drained: int = 0
    ) -> None:
        """413, after reading what is left of the body (bounded), so the client is done writing
        and reads the answer instead of a reset."""
        while drain and drained <= self.drain_bytes:
            message = await receive()
            if message["type"] != "http.request":
                break
            drained += len(message.get("body", b""))
            drain = message.get("more_body", False)
        await _answer(
            scope,
            send,
            413,
            f"request body larger than {self.max_bytes} bytes (COGRL_MAX_BODY_BYTES)",
            close=True,
        )


async def _answer(
    scope: Scope,
    send: Send,
    status: int,
    detail: str,
    *,
    close: bool = False,
    retry_after: int | None = None,
) -> None:
    """An error answered by the middleware itself, a problem as the app's errors are."""
    body = json.dumps(problem_body(status, detail, scope.get("path", ""))).encode()
    headers = [
        (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
        (b"content-length", str(len(body)).encode()),
    ]
    if close:
        headers.append((b"connection", b"close"))
    if retry_after is not None:
        headers.append((b"retry-after", str(retry_after).encode()))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class InFlightLimit:
    """At most `limit` requests inside the app at once; the rest wait here, holding nothing.

    FastAPI runs a request's sync dependencies and its route in separate threadpool calls, and the
    request's session keeps its connection between them: with more requests in flight than pooled
    connections, requests that hold a connection wait for a thread while requests that hold a
    thread wait for a connection, until the pool times out. Keeping the requests in flight below
    the pool size (app.db) removes the wait; one that cannot get in within `wait_s` gets 503.
    """

    def __init__(
        self,
        app: ASGIApp,
        limit: int,
        wait_s: float = 30.0,
        exempt: tuple[str, ...] = ("/healthz",),
    ) -> None:
        self.app, self.limit, self.wait_s, self.exempt = app, limit, wait_s, exempt
        self.slots: asyncio.Semaphore | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.exempt:
            await self.app(scope, receive, send)
            return
        if self.slots is None:
            self.slots = asyncio.Semaphore(self.limit)  # created in the server's event loop
        try:
            await asyncio.wait_for(self.slots.acquire(), self.wait_s)
        except TimeoutError:
            await _answer(scope, send, 503, "the server is busy; try again shortly", retry_after=2)
            return
        try:
            await self.app(scope, receive, send)
        finally:
            self.slots.release()


# Methods a label may name; a client may send any token as its method, and a label value it
# chooses would be a new series each time.
_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
UNMATCHED = "unmatched"
# (path pattern, methods or None for any, the path template), in the router's order.
Templates = list[tuple[re.Pattern[str], frozenset[str] | None, str]]


def route_templates(app: Any) -> Templates:
    """The app's routes as FastAPI lists them for its OpenAPI schema (included routers
    flattened, with their prefixes), each with the pattern the router matches it by."""
    table: Templates = []
    for route in iter_route_contexts(getattr(app, "routes", [])):
        pattern, template = getattr(route, "path_regex", None), route.path_format
        if isinstance(pattern, re.Pattern) and template:
            table.append((pattern, frozenset(route.methods) if route.methods else None, template))
    return table


def route_template(table: Templates, method: str, path: str) -> str:
    """The path template of the route a request is for (`/v1/jobs/{job_id}`), never its raw
    path, so the labels stay as few as the routes: the first route whose path and method match,
    else the first whose path does (the router's 405), else `unmatched`. Matched here rather than
    read from what the router noted, so a request answered before it reached the router (a 413,
    408 or 503 from the middleware below) is labelled by its route too."""
    partial = None
    for pattern, methods, template in table:
        if pattern.match(path):
            if methods is None or method in methods:
                return template
            partial = partial or template
    return partial or UNMATCHED


class RequestMetrics:
    """Calls `record(method, route, status, seconds)` once per HTTP request, when its answer is
    sent (app.metrics counts them). Outside the body and in-flight limits, so that their refusals
    are counted too; a request that raises is recorded as the 500 the server answers."""

    def __init__(self, app: ASGIApp, record: Callable[[str, str, int, float], None]) -> None:
        self.app, self.record = app, record
        self.table: Templates | None = None  # on the first request: routes are added after

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def watch(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, watch)
        finally:
            if self.table is None:
                self.table = route_templates(scope.get("app"))
            method = scope["method"] if scope["method"] in _METHODS else "other"
            route = route_template(self.table, scope["method"], scope["path"])
            self.record(method, route, status, time.perf_counter() - start)
