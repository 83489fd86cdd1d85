"""API keys: created once, shown once, stored only as a SHA-256 of the whole key.

A key reads `cgrl_<id>_<secret>`: the `cgrl_` prefix makes a leaked key recognisable to secret
scanners, `<id>` (16 hex) is the public handle that `cogrl keys list` shows and jobs record as
their owner, and `<secret>` carries 256 random bits, so a plain SHA-256 is enough (no slow hash
is needed for high-entropy secrets). The key is found by its id and verified with a constant-time
comparison of the digests.

A key verified against the database is kept in this process for COGRL_KEY_CACHE_S (2 s by
default), by the digest of the whole key: within that window a request with it costs no query.
A revocation is seen at once all the same where the rate limiter runs in Redis (production):
revoking leaves a mark there that every request's rate-limit visit reads in its one round trip
(app.auth.ratelimit). Without Redis (the embedded default), another process's revocation is seen
within the window (docs/decisions.md, "A verified key is kept for two seconds").
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import ratelimit
from app.db import utcnow
from app.models import ApiKey
from app.settings import get_settings
from app.ttl import TtlCache

PREFIX = "cgrl_"
SCOPES = ("read", "submit", "admin")
_ID_LEN = 16
MAX_KEY_LEN = 128  # longer Authorization values are refused before any lookup


@dataclass(frozen=True)
class IssuedKey:
    id: str
    scope: str
    name: str
    key: str  # the only time the whole key exists outside the caller's hands


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def create_key(session: Session, *, scope: str, name: str = "") -> IssuedKey:
    if scope not in SCOPES:
        raise ValueError(f"scope must be one of {', '.join(SCOPES)}")
    key_id = secrets.token_hex(_ID_LEN // 2)
    key = f"{PREFIX}{key_id}_{secrets.token_urlsafe(32)}"
    session.add(ApiKey(id=key_id, name=name[:64], scope=scope, hash=digest(key)))
    session.flush()
    return IssuedKey(id=key_id, scope=scope, name=name[:64], key=key)


def key_id_of(key: str) -> str | None:
    """The public id inside a well-formed key, else None."""
    if (
        len(key) > MAX_KEY_LEN
        or not key.startswith(PREFIX)
        or key[len(PREFIX) + _ID_LEN : len(PREFIX) + _ID_LEN + 1] != "_"
    ):
        return None
    key_id = key[len(PREFIX) : len(PREFIX) + _ID_LEN]
    return key_id if all(c in "0123456789abcdef" for c in key_id) else None


def authenticate(session: Session, key: str) -> ApiKey | None:
    """The live key row this secret belongs to, or None (unknown, revoked or malformed)."""
    key_id = key_id_of(key)
    row = session.get(ApiKey, key_id) if key_id else None
    # Compare even when the row is missing, so a wrong id and a wrong secret take the same path.
    expected = row.hash if row is not None else "0" * 64
    if not hmac.compare_digest(expected, digest(key)) or row is None or row.revoked_at is not None:
        return None
    return row


def find_live_key(session: Session, key_id: str) -> ApiKey | None:
    row = session.get(ApiKey, key_id) if len(key_id) == _ID_LEN else None
    return row if row is not None and row.revoked_at is None else None


def list_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at)))


def revoke_key(session: Session, key_id: str) -> bool:
    row = session.get(ApiKey, key_id)
    if row is None or row.revoked_at is not None:
        return False
    row.revoked_at = utcnow()
    session.flush()
    VERIFIED.forget(key_id)
    ratelimit.mark_revoked(key_id, get_settings())
    return True


@dataclass(frozen=True)
class Verified:
    """What a request needs of a live key, as the database said a moment ago."""

    id: str
    scope: str


class VerifiedKeys:
    """Keys this process verified lately, by the sha256 of the whole key. Only keys that passed
    the database's check get in, so unknown keys cannot fill it; at most `size`, oldest out."""

    def __init__(self, size: int = 4096) -> None:
        self.cache: TtlCache[str, Verified] = TtlCache(size)

    def get(self, key: str, ttl_s: float) -> Verified | None:
        return self.cache.get(digest(key), ttl_s)

    def put(self, key: str, row: ApiKey) -> Verified:
        return self.cache.put(digest(key), Verified(row.id, row.scope))

    def forget(self, key_id: str) -> None:
        self.cache.forget(lambda v: v.id == key_id)


VERIFIED = VerifiedKeys()
