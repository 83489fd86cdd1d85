"""Request body cap (413) and a bound on requests in flight (below the database pool).

Starlette does not limit bodies, so we do (413 past the limit).

The body is read up front, up to the cap, whether or not it declares a length (chunked uploads
too); bodies are small by design, so buffering them costs nothing.

A refused body is drained (read and dropped, up to `drain_bytes`, 1 MiB or 16 caps) before the 413
is sent with `Connection: close`. Closing a socket with unread data makes the kernel send a reset,
and a client that writes its whole body before reading (Python's urllib, curl without
Expect) then sees ECONNRESET or a broken pipe instead of the 413. Past `drain_bytes` the
connection is closed at once: a client streaming megabytes at a 64 KiB API gets the reset.
"""

from __future__ import annotations

import asyncio
import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodyLimit:
    def __init__(self, app: ASGIApp, max_bytes: int, drain_bytes: int | None = None) -> None:
        self.app, self.max_bytes = app, max_bytes
        self.drain_bytes = drain_bytes if drain_bytes is not None else max(1 << 20, 16 * max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(receive, send, drain=int(declared) <= self.drain_bytes)
            return
        messages: list[Message] = []
        size = 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > self.max_bytes:
                await self._refuse(
                    receive, send, drain=message.get("more_body", False), drained=size
                )
                return
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, receive: Receive, send: Send, drain: bool, drained: int = 0) -> None:
        """413, after reading what is left of the body (bounded), so the client is done writing
        and reads the answer instead of a reset."""
        while drain and drained <= self.drain_bytes:
            message = await receive()
            if message["type"] != "http.request":
                break
            drained += len(message.get("body", b""))
            drain = message.get("more_body", False)
        body = json.dumps(
            {"detail": f"request body larger than {self.max_bytes} bytes (COGRL_MAX_BODY_BYTES)"}
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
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
            body = json.dumps({"detail": "the server is busy; try again shortly"}).encode()
            await send(
                {
                    "type": "http.response.start",
                    "status": 503,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"retry-after", b"2"),
                        (b"content-length", str(len(body)).encode()),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        try:
            await self.app(scope, receive, send)
        finally:
            self.slots.release()
