"""Moving artifacts' bytes between the rows (`artifacts.content`, as written before the store)
and the artifact store, a batch per transaction (`cogrl artifacts migrate [--reverse]`).

Forward, a batch uploads each row's bytes under a key made from the row's id, then in the same
transaction sets `key` and clears `content`, on condition that the row still holds those bytes
(a row rewritten meanwhile keeps what it has, and the upload is removed). Until the commit every
row still has its content: a crash mid-batch leaves them all readable, and a re-run uploads the
same keys again and goes on. Bytes that do not match the row's sha256 are left in the row and
reported.

Backward (`--reverse`, with the workers stopped: it is the way down before a downgrade below
migration 0013), a batch reads each object, checked against the sha256, into `content`, clears
`key`, and deletes the objects once it has committed."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.artifacts.service import ArtifactCorrupt, new_key
from app.artifacts.store import ArtifactStore, ObjectMissing, get_store
from app.db import rows_changed
from app.models import Artifact


@dataclass
class Batch:
    """What one batch did; `last_id` is where the next one starts."""

    moved: int = 0
    bytes: int = 0
    last_id: str | None = None
    refused: list[str] = field(default_factory=list)  # "artifact <id>: why", left as they were


def to_store(session: Session, batch: int, after: str | None = None) -> Batch:
    """Move the bytes of up to `batch` rows (ids after `after`) into the store; the caller's
    transaction commits them."""
    store = get_store()
    done = Batch()
    query = select(Artifact.id).where(Artifact.content.is_not(None)).order_by(Artifact.id)
    if after is not None:
        query = query.where(Artifact.id > after)
    uploaded: list[str] = []
    try:
        for art_id in session.scalars(query.limit(batch)).all():
            done.last_id = art_id
            row = session.execute(
                select(
                    Artifact.kind,
                    Artifact.run_id,
                    Artifact.job_id,
                    Artifact.filename,
                    Artifact.sha256,
                    Artifact.content,
                ).where(Artifact.id == art_id)
            ).one()  # one row's bytes in memory at a time
            kind, run_id, job_id, filename, sha256, content = row
            if content is None:
                continue
            content = bytes(content)
            if hashlib.sha256(content).hexdigest() != sha256:
                done.refused.append(f"artifact {art_id}: its bytes do not match its sha256")
                continue
            key = new_key(kind, run_id or job_id, filename, art_id)  # a re-run writes the same key
            store.put(key, content)
            uploaded.append(key)
            changed = rows_changed(
                session.execute(
                    update(Artifact)
                    .where(Artifact.id == art_id, Artifact.sha256 == sha256)
                    .where(Artifact.content.is_not(None))
                    .values(key=key, content=None)
                    .execution_options(synchronize_session=False)
                )
            )
            if not changed:
                store.delete(key)  # rewritten meanwhile: it keeps what it has
                uploaded.remove(key)
                continue
            done.moved += 1
            done.bytes += len(content)
        session.flush()
    except BaseException:
        _forget(store, uploaded)
        raise
    return done


def to_rows(session: Session, batch: int, after: str | None = None) -> tuple[Batch, list[str]]:
    """Bring the bytes of up to `batch` rows back from the store into `content`; the keys to
    delete once the caller's transaction has committed."""
    store = get_store()
    done = Batch()
    query = (
        select(Artifact)
        .where(Artifact.key.is_not(None), Artifact.content.is_(None))
        .order_by(Artifact.id)
    )
    if after is not None:
        query = query.where(Artifact.id > after)
    keys: list[str] = []
    for art in session.scalars(query.limit(batch)).all():
        art_id = done.last_id = art.id
        if art.key is None:
            continue
        try:
            data = store.get(art.key)
        except ObjectMissing as exc:
            done.refused.append(f"artifact {art_id}: {exc}")
            continue
        if hashlib.sha256(data).hexdigest() != art.sha256:
            done.refused.append(f"artifact {art_id}: {ArtifactCorrupt.__name__}, left in the store")
            continue
        keys.append(art.key)
        art.content, art.key = data, None
        session.flush()
        session.expunge(art)  # one row's bytes in memory at a time
        done.moved += 1
        done.bytes += len(data)
    return done, keys


def _forget(store: ArtifactStore, keys: list[str]) -> None:
    for key in keys:
        try:
            store.delete(key)
        except Exception:  # best effort: the same keys are written again by a re-run
            pass
