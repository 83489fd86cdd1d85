"""The per-key rate limit: a fixed one-minute window counted in Redis, so every API process
shares it. On the embedded default (no Redis) the count is kept in process, which is exact for
the single API process `cogrl up` runs.

If Redis cannot be reached the limit fails open (and is not asked again for a few seconds): a
down rate limiter must not take the whole API down with it; `/readyz` reports the broker.

A keyed request's visit (`visit_key`) is async, on the event loop, and asks one more thing in the
same round trip: whether the key was revoked since this process last read it from the database
(app.auth.keys keeps verified keys for COGRL_KEY_CACHE_S; a revocation leaves a mark here).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import weakref
from asyncio import AbstractEventLoop, get_running_loop
from functools import lru_cache

import redis
import redis.asyncio

from app.settings import Settings

log = logging.getLogger("cogrl")
WINDOW_S = 60
_BACKOFF_S = 5.0


# A revoked key's mark outlives every process's cache of it (app.auth.keys, COGRL_KEY_CACHE_S le 60).
REVOKED_MARK_S = 120


def revoked_mark(key_id: str) -> str:
    return f"cogrl:revoked:{key_id}"


def _window_key(who: str, window: int) -> str:
    return f"cogrl:ratelimit:{who}:{window}"


class MemoryCounter:
    def __init__(self) -> None:
        self.window = -1
        self.counts: dict[str, int] = {}
        self.lock = threading.Lock()

    async def visit(self, who: str, window: int | None, key_id: str) -> tuple[int, bool]:
        # No mark to read: a revocation in this process already dropped the key from its cache
        # (app.auth.keys), and another process's memory is not ours to read.
        return (self.hit(who, window) if window is not None else 0), False

    def mark_revoked(self, key_id: str) -> None:
        pass  # as above: nobody else reads this process's memory

    def hit(self, who: str, window: int) -> int:
        with self.lock:
            if window != self.window:
                self.window, self.counts = window, {}
            self.counts[who] = self.counts.get(who, 0) + 1
            return self.counts[who]


class RedisCounter:
    def __init__(self, url: str) -> None:
        self.url = url
        self.client = redis.Redis.from_url(url, socket_connect_timeout=0.5, socket_timeout=0.5)
        self.down_until = 0.0
        # An asyncio client belongs to its event loop (a test client runs several, one at a time).
        self.async_clients: weakref.WeakKeyDictionary[AbstractEventLoop, redis.asyncio.Redis] = (
            weakref.WeakKeyDictionary()
        )

    def _async_client(self) -> redis.asyncio.Redis:
        loop = get_running_loop()
        client = self.async_clients.get(loop)
        if client is None:
            client = redis.asyncio.Redis.from_url(
                self.url, socket_connect_timeout=0.5, socket_timeout=0.5
            )
            self.async_clients[loop] = client
        return client

    async def visit(self, who: str, window: int | None, key_id: str) -> tuple[int, bool]:
        """The request's count in this window (0 when not counted) and whether `key_id` carries
        a revocation mark, in one round trip."""
        if time.monotonic() < self.down_until:
            return 0, False
        try:
            pipe = self._async_client().pipeline(transaction=False)
            if window is not None:
                key = _window_key(who, window)
                pipe.incr(key)
                pipe.expire(key, WINDOW_S + 1)
            pipe.exists(revoked_mark(key_id))
            *counted, revoked = await pipe.execute()
            return (int(counted[0]) if counted else 0), bool(revoked)
        except (redis.RedisError, OSError) as exc:
            self._back_off(exc)
            return 0, False

    def mark_revoked(self, key_id: str) -> None:
        try:
            self.client.set(revoked_mark(key_id), 1, ex=REVOKED_MARK_S)
        except redis.RedisError as exc:
            self._back_off(exc)

    def _back_off(self, exc: Exception) -> None:
        log.warning(
            "rate limiter unreachable (%s); not limiting for %.0fs", type(exc).__name__, _BACKOFF_S
        )
        self.down_until = time.monotonic() + _BACKOFF_S

    def hit(self, who: str, window: int) -> int:
        if time.monotonic() < self.down_until:
            return 0
        key = _window_key(who, window)
        try:
            pipe = self.client.pipeline(transaction=False)  # one round trip, no MULTI/EXEC
            pipe.incr(key)
            pipe.expire(key, WINDOW_S + 1)
            count, _ = pipe.execute()
            return int(count)
        except redis.RedisError as exc:
            self._back_off(exc)
            return 0


@lru_cache
def _counter(url: str) -> MemoryCounter | RedisCounter:
    return MemoryCounter() if url.startswith("memory://") else RedisCounter(url)


def check_rate(who: str, settings: Settings) -> int | None:
    """None when `who` may go on; else the seconds to wait (the Retry-After value)."""
    limit = settings.rate_limit_per_minute
    if limit <= 0:
        return None
    now = time.time()
    window = int(now // WINDOW_S)
    if _counter(settings.rate_limit_backend).hit(who, window) <= limit:
        return None
    return max(1, math.ceil((window + 1) * WINDOW_S - now))


async def visit_key(key_id: str, settings: Settings) -> tuple[int | None, bool]:
    """For a request made with key `key_id`: (None when it may go on, else the seconds to wait;
    whether the key was revoked since this process verified it)."""
    limit = settings.rate_limit_per_minute
    now = time.time()
    window = int(now // WINDOW_S) if limit > 0 else None
    count, revoked = await _counter(settings.rate_limit_backend).visit(
        f"key:{key_id}", window, key_id
    )
    if window is None or count <= limit:
        return None, revoked
    return max(1, math.ceil((window + 1) * WINDOW_S - now)), revoked


def mark_revoked(key_id: str, settings: Settings) -> None:
    """Tell every API process that shares this backend that `key_id` is revoked."""
    _counter(settings.rate_limit_backend).mark_revoked(key_id)
