"""Server-Timing (W3C): where a request's time went, in the response's own headers.

Every response gets `Server-Timing: db;dur=3.1;desc="4 queries", library;dur=..., total;dur=...`.
`db` is the SQL time the request spent in the driver (every statement, from the engine's cursor
events); the named phases are the steps worth telling apart (reading the library's state,
bringing the matcher forward, the nearest-case query); `gc0` to `gc2` are pauses of the cyclic
garbage collector that fell inside the request; `total` runs from the request's arrival
to the response's first byte. Browsers' developer tools show the header; the latency bench reads
it to say which step a slow request spent its time in (docs/benchmarks.md).

The phases live in a context variable holding one dict per request. Starlette runs sync routes
and dependencies in worker threads with a copy of the context, and the copy holds the same dict,
so what they add is what the middleware sends. Off in production unless asked for
(`COGRL_SERVER_TIMING`), since timings can tell an outsider more than a reply should.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any

from sqlalchemy import event
from sqlalchemy.engine import Engine
from starlette.types import ASGIApp, Message, Receive, Scope, Send

# Per phase: milliseconds and how many times it ran.
Phases = dict[str, list[float]]
_current: ContextVar[Phases | None] = ContextVar("cogrl_server_timing", default=None)


def add(name: str, ms: float) -> None:
    phases = _current.get()
    if phases is not None:
        entry = phases.setdefault(name, [0.0, 0])
        entry[0] += ms
        entry[1] += 1


@contextmanager
def phase(name: str) -> Iterator[None]:
    """Time the block (or, as a decorator, each call) as `name` in this request's Server-Timing;
    nothing outside a request."""
    if _current.get() is None:
        yield
        return
    start = time.perf_counter()
    try:
        yield
    finally:
        add(name, 1000 * (time.perf_counter() - start))


def header(phases: Phases, total_ms: float) -> str:
    parts = []
    for name, (ms, count) in phases.items():
        desc = f';desc="{int(count)} queries"' if name == "db" else ""
        parts.append(f"{name};dur={ms:.2f}{desc}")
    parts.append(f"total;dur={total_ms:.2f}")
    return ", ".join(parts)


def parse(value: str) -> dict[str, float]:
    """A Server-Timing header as {name: milliseconds} (what the bench reads)."""
    out: dict[str, float] = {}
    for item in value.split(","):
        name, *params = (p.strip() for p in item.split(";"))
        for p in params:
            if p.startswith("dur="):
                out[name] = float(p[4:])
    return out


_gc_started: list[float] = []


def _on_gc(event: str, info: dict[str, Any]) -> None:
    # Runs in the thread whose allocation triggered the collection: a request thread carries its
    # context, so a pause of the cyclic collector is charged to the request it stalled.
    if event == "start":
        _gc_started.append(time.perf_counter())
    elif _gc_started:
        add(f"gc{info.get('generation', '')}", 1000 * (time.perf_counter() - _gc_started.pop()))


def time_collections() -> None:
    """Charge the cyclic garbage collector's pauses to the request they fall in (`gc0` to `gc2`)."""
    if _on_gc not in gc.callbacks:
        gc.callbacks.append(_on_gc)


class ServerTiming:
    """ASGI middleware: collects a request's phases and sends them with the response's headers."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        time_collections()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        phases: Phases = {}
        token = _current.set(phases)
        start = time.perf_counter()

        async def timed_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                value = header(phases, 1000 * (time.perf_counter() - start))
                message = {
                    **message,
                    "headers": [*message.get("headers", []), (b"server-timing", value.encode())],
                }
            await send(message)

        try:
            await self.app(scope, receive, timed_send)
        finally:
            _current.reset(token)


def time_statements(engine: Engine) -> None:
    """Count every statement's time on this engine as the current request's `db` phase."""

    @event.listens_for(engine, "before_cursor_execute")
    def _before(
        conn: Any, cursor: Any, statement: Any, params: Any, context: Any, many: Any
    ) -> None:
        conn.info.setdefault("cogrl_t0", []).append(time.perf_counter())

    @event.listens_for(engine, "after_cursor_execute")
    def _after(
        conn: Any, cursor: Any, statement: Any, params: Any, context: Any, many: Any
    ) -> None:
        started = conn.info.get("cogrl_t0")
        if started:
            add("db", 1000 * (time.perf_counter() - started.pop()))

    @event.listens_for(engine, "handle_error")
    def _failed(context: Any) -> None:  # a failed statement has no after_cursor_execute
        started = context.connection.info.get("cogrl_t0") if context.connection else None
        if started:
            add("db", 1000 * (time.perf_counter() - started.pop()))
