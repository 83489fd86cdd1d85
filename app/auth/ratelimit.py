"""The per-key rate limit: a fixed one-minute window counted in Redis, so every API process
shares it. On the embedded default (no Redis) the count is kept in process, which is exact for
the single API process `cogrl up` runs.

If Redis cannot be reached the limit fails open (and is not asked again for a few seconds): a
down rate limiter must not take the whole API down with it; `/readyz` reports the broker.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from functools import lru_cache

import redis

from app.settings import Settings

log = logging.getLogger("cogrl")
WINDOW_S = 60
_BACKOFF_S = 5.0


class MemoryCounter:
    def __init__(self) -> None:
        self.window = -1
        self.counts: dict[str, int] = {}
        self.lock = threading.Lock()

    def hit(self, who: str, window: int) -> int:
        with self.lock:
            if window != self.window:
                self.window, self.counts = window, {}
            self.counts[who] = self.counts.get(who, 0) + 1
            return self.counts[who]


class RedisCounter:
    def __init__(self, url: str) -> None:
        self.client = redis.Redis.from_url(url, socket_connect_timeout=0.5, socket_timeout=0.5)
        self.down_until = 0.0

    def hit(self, who: str, window: int) -> int:
        if time.monotonic() < self.down_until:
            return 0
        key = f"cogrl:ratelimit:{who}:{window}"
        try:
            pipe = self.client.pipeline(transaction=False)  # one round trip, no MULTI/EXEC
            pipe.incr(key)
            pipe.expire(key, WINDOW_S + 1)
            count, _ = pipe.execute()
            return int(count)
        except redis.RedisError as exc:
            log.warning(
                "rate limiter unreachable (%s); not limiting for %.0fs",
                type(exc).__name__,
                _BACKOFF_S,
            )
            self.down_until = time.monotonic() + _BACKOFF_S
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
