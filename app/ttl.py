"""A bounded map whose entries are believed for a while: what this process learned from the
database and may answer from without asking again (verified keys, app.auth.keys; what serving
a policy needs, app.policies.service). The window is the caller's, per read, so a setting can
change it; entries past `size` go out oldest first."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


class TtlCache(Generic[K, V]):
    def __init__(self, size: int = 4096) -> None:
        self.size = size
        self.entries: OrderedDict[K, tuple[float, V]] = OrderedDict()
        self.lock = threading.Lock()  # routes read it on the event loop, refreshes in threads

    def get(self, key: K, ttl_s: float) -> V | None:
        """The value stored under `key` less than `ttl_s` seconds ago, else None."""
        if ttl_s <= 0:
            return None
        with self.lock:
            entry = self.entries.get(key)
        if entry is None or time.monotonic() - entry[0] >= ttl_s:
            return None
        return entry[1]

    def put(self, key: K, value: V) -> V:
        with self.lock:
            self.entries[key] = (time.monotonic(), value)
            self.entries.move_to_end(key)
            while len(self.entries) > self.size:
                self.entries.popitem(last=False)
        return value

    def forget(self, which: Callable[[V], bool]) -> None:
        """Drop every entry whose value `which` picks."""
        with self.lock:
            for key in [k for k, (_, v) in self.entries.items() if which(v)]:
                del self.entries[key]
