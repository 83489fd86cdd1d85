"""A verified key is believed for COGRL_KEY_CACHE_S without a query, and a revocation is still
seen at once where the rate limiter runs in Redis (app.auth.keys, app.auth.ratelimit).

In process against the real PostgreSQL test database and the real Redis. "Another process"
revokes here by writing the row and the Redis mark as `cogrl keys revoke` does, without touching
this process's cache."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient
from sqlalchemy import event, update

from app.auth import keys, ratelimit
from app.db import utcnow
from app.models import ApiKey
from app.settings import get_settings
from tests.conftest import REDIS_URL


def auth(k: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {k}"}


@contextmanager
def key_queries(db: Any) -> Iterator[list[str]]:
    """The statements on the test's connection that read the api_keys table."""
    seen: list[str] = []

    def watch(_conn: Any, _cursor: Any, statement: str, *_: Any) -> None:
        if "api_keys" in statement:
            seen.append(statement)

    conn = db.connection()
    event.listen(conn, "before_cursor_execute", watch)
    try:
        yield seen
    finally:
        event.remove(conn, "before_cursor_execute", watch)


def revoke_elsewhere(db: Any, key_id: str, *, mark: bool) -> None:
    """What another API process or the CLI does: the row, and (with Redis) the mark."""
    db.execute(update(ApiKey).where(ApiKey.id == key_id).values(revoked_at=utcnow()))
    db.flush()
    if mark:
        ratelimit.mark_revoked(key_id, get_settings())


@pytest.fixture
def redis_limited(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("COGRL_RATE_LIMIT_URL", REDIS_URL)
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_a_verified_key_costs_no_query_within_the_window(
    keyed: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COGRL_KEY_CACHE_S", "60")  # a slow machine's five requests fit in it
    get_settings.cache_clear()
    issued = keys.create_key(db, scope="read")
    with key_queries(db) as seen:
        for _ in range(5):
            assert keyed.get("/v1/session", headers=auth(issued.key)).status_code == 200
    assert len(seen) == 1, seen  # the first request verified it; the next four believed it
    # A wrong secret for the same id is never believed: the cache is keyed by the whole key.
    wrong = issued.key[:-1] + ("A" if issued.key[-1] != "A" else "B")
    assert keyed.get("/v1/session", headers=auth(wrong)).status_code == 401


def test_a_revocation_elsewhere_is_seen_at_once_through_redis(
    redis_limited: None, keyed: TestClient, db: Any
) -> None:
    issued = keys.create_key(db, scope="read")
    assert keyed.get("/v1/session", headers=auth(issued.key)).status_code == 200
    revoke_elsewhere(db, issued.id, mark=True)
    resp = keyed.get("/v1/session", headers=auth(issued.key))
    assert resp.status_code == 401 and "revoked" in resp.json()["detail"]
    redis.Redis.from_url(REDIS_URL).delete(ratelimit.revoked_mark(issued.id))
    # The mark gone, the database still says revoked: the key left this process's cache.
    assert keyed.get("/v1/session", headers=auth(issued.key)).status_code == 401


def test_without_redis_a_revocation_elsewhere_is_seen_within_the_window(
    monkeypatch: pytest.MonkeyPatch, keyed: TestClient, db: Any
) -> None:
    monkeypatch.setenv("COGRL_RATE_LIMIT_URL", "memory://")
    monkeypatch.setenv("COGRL_KEY_CACHE_S", "60")
    get_settings.cache_clear()
    issued = keys.create_key(db, scope="read")
    assert keyed.get("/v1/session", headers=auth(issued.key)).status_code == 200
    revoke_elsewhere(db, issued.id, mark=False)
    # Believed until the window ends (the documented bound), then read again and refused.
    assert keyed.get("/v1/session", headers=auth(issued.key)).status_code == 200
    monkeypatch.setenv("COGRL_KEY_CACHE_S", "0")
    get_settings.cache_clear()
    assert keyed.get("/v1/session", headers=auth(issued.key)).status_code == 401


def test_revoking_in_this_process_forgets_the_key_at_once(keyed: TestClient, db: Any) -> None:
    issued = keys.create_key(db, scope="submit")
    assert keyed.get("/v1/jobs", headers=auth(issued.key)).status_code == 200
    assert keys.revoke_key(db, issued.id)
    assert keyed.get("/v1/jobs", headers=auth(issued.key)).status_code == 401


def test_the_cache_holds_verified_keys_only_and_a_bounded_number() -> None:
    cache = keys.VerifiedKeys(size=2)
    rows = [ApiKey(id=f"{i:016x}", scope="read", hash="0" * 64) for i in range(3)]
    for i, row in enumerate(rows):
        cache.put(f"key-{i}", row)
    assert cache.get("key-0", 60) is None  # the oldest went out
    assert cache.get("key-2", 60) is not None and cache.get("key-2", 0) is None
    assert cache.get("never-verified", 60) is None
    cache.forget(rows[2].id)
    assert cache.get("key-2", 60) is None


def test_a_key_last_used_stamp_is_still_written(keyed: TestClient, db: Any) -> None:
    issued = keys.create_key(db, scope="read")
    assert db.get(ApiKey, issued.id).last_used_at is None
    assert keyed.get("/v1/session", headers=auth(issued.key)).status_code == 200
    db.flush()  # what the request's commit does in production (the test's session has no end)
    db.expire_all()
    assert db.get(ApiKey, issued.id).last_used_at is not None
