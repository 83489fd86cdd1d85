"""`Idempotency-Key` on `POST /v1/jobs`: a retried submit never makes a second job.

The same key with the same body, from the same principal within 24 hours, answers the job the
first request made (no second job, nothing enqueued again); the same key with another body is a
409. Keys are per principal (an API key's id; "local" for the open local user), so two users'
keys never meet. What is compared is a SHA-256 of the canonical validated body (sorted keys,
defaults filled in), so `{"restarts": 1}` spelled out or left to its default is the same body.

Two concurrent requests with one key both find no row and both build a job; the primary key
(principal, key) lets one insert, and the other's transaction, its job included, rolls back before
anything is enqueued. It then reads the winner's row. A scenario never seen before is raced for
first, in app.scenarios.service.store: the loser waits for the winner's spec row and then uses it
(tests/test_idempotency_race.py forces that interleaving). Expired rows are deleted lazily (at most
once a minute per API process, and a stale row for the key at hand at once).
"""

from __future__ import annotations

import hashlib
import json
import time
from datetime import timedelta

from pydantic import BaseModel
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.auth.service import Principal
from app.db import rows_changed, utcnow
from app.errors import Conflict, InvalidField, QuotaExceeded
from app.jobs import service
from app.models import IdempotencyKey, Job

HEADER = "Idempotency-Key"
TTL = timedelta(hours=24)
MAX_KEY_LENGTH = 255
SWEEP_EVERY_S = 60.0
_last_sweep = 0.0


def principal_name(principal: Principal) -> str:
    return principal.key_id or "local"


def body_hash(body: BaseModel) -> str:
    """The fingerprint of a request's body: a replay must repeat it."""
    canonical = json.dumps(body.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def check_key(key: str) -> str:
    if not 1 <= len(key) <= MAX_KEY_LENGTH or not all(33 <= ord(c) <= 126 for c in key):
        raise InvalidField(
            (HEADER,),
            f"must be 1 to {MAX_KEY_LENGTH} printable ASCII characters without spaces (a UUID, say)",
            part="header",
        )
    return key


def sweep(session: Session, force: bool = False) -> int:
    """Delete expired keys, at most once every SWEEP_EVERY_S in this process unless forced."""
    global _last_sweep
    now = time.monotonic()
    if not force and now - _last_sweep < SWEEP_EVERY_S:
        return 0
    _last_sweep = now
    return (
        rows_changed(
            session.execute(delete(IdempotencyKey).where(IdempotencyKey.expires_at <= utcnow()))
        )
        or 0
    )


def _live(session: Session, principal: str, key: str) -> IdempotencyKey | None:
    return session.scalar(
        select(IdempotencyKey).where(
            IdempotencyKey.principal == principal,
            IdempotencyKey.key == key,
            IdempotencyKey.expires_at > utcnow(),
        )
    )


def _replay(session: Session, row: IdempotencyKey, digest: str, key: str) -> Job:
    if row.body_hash != digest:
        raise Conflict(
            f"{HEADER} {key[:64]!r} was used with another body (for job {row.job_id}) within the last "
            f"{TTL.total_seconds() / 3600:.0f} h; send a new key for a new job"
        )
    job = session.get(Job, row.job_id)
    if job is None:  # the job was deleted (its key goes with it): as absent as an unknown key
        raise Conflict(f"the job of {HEADER} {key[:64]!r} no longer exists; send a new key")
    return job


def submit(
    session: Session, submission: service.Submission, digest: str, principal: Principal, key: str
) -> tuple[Job, bool]:
    """The job for this key: (job, True) when this request made and committed it, its runs
    stamped for the caller to send (service.send_new_runs), (job, False) when an earlier
    request with the same key and body (`digest`, body_hash) did. Commits."""
    key, owner = check_key(key), principal_name(principal)
    sweep(session)
    row = _live(session, owner, key)
    if row is not None:
        return _replay(session, row, digest, key), False
    # A stale row for this key would collide with the new one: it is past its 24 h, so it goes now.
    session.execute(
        delete(IdempotencyKey).where(
            IdempotencyKey.principal == owner,
            IdempotencyKey.key == key,
            IdempotencyKey.expires_at <= utcnow(),
        )
    )
    try:
        job = service.create_job(
            session, submission, owner=principal.key_id, viewer=principal, stamped=True
        )
    except QuotaExceeded:
        # A racing request with this key may have committed its job meanwhile (the quota check
        # waited for it): then this is its retry, answered with that job, not a refusal.
        session.rollback()
        row = _live(session, owner, key)
        if row is None:
            raise
        return _replay(session, row, digest, key), False
    session.add(
        IdempotencyKey(
            principal=owner, key=key, body_hash=digest, job_id=job.id, expires_at=utcnow() + TTL
        )
    )
    try:
        session.commit()
    except IntegrityError:
        # Another request with this key committed first: our job is rolled back with the key row.
        session.rollback()
        row = _live(session, owner, key)
        if row is None:
            raise Conflict(
                f"another request with {HEADER} {key[:64]!r} is under way; retry"
            ) from None
        return _replay(session, row, digest, key), False
    return job, True
