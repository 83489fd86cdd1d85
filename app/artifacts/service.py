"""What a run stores: policies, checkpoints, episodes, pictures and exports. Their bytes are
objects in the artifact store (app/artifacts/store.py), each under a key used once; the
`artifacts` row keeps the key, kind, size and sha256 (docs/decisions.md, "Artifacts live in an
object store; their rows in PostgreSQL").

Writing: `save_artifact` puts the bytes under a new key, then points a row at it. The row's
change and the objects agree at every commit: an object written in a transaction that does not
commit is deleted when it ends, and an object a row stops pointing at (a checkpoint's previous
save, a deleted row) is deleted only once that change has committed. A crash in between leaves
at worst an object no row names, never a row whose object is gone or half-written.

Reading goes through `artifact_bytes` (whole, checked against the row's sha256) and
`artifact_stream` (chunks of a byte range, checked when it is the whole file); rows written
before the store keep their bytes in `content` and are read from there until
`cogrl artifacts migrate` moves them."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from sqlalchemy import event, select
from sqlalchemy.orm import Session, SessionTransaction

from app.artifacts.store import CHUNK, ArtifactStore, ObjectMissing, StoreError, get_store
from app.db import utcnow
from app.models import Artifact, new_id

log = logging.getLogger("cogrl")

# session.info entries: objects written in the open transaction (deleted if it ends without
# trying to commit), the same once a commit has begun (kept if it fails: the commit may have
# landed, and an object no row names costs only space), and objects to delete once it commits
# (rows no longer point at them).
_WRITTEN = "cogrl.artifacts.written"
_COMMITTING = "cogrl.artifacts.committing"
_DOOMED = "cogrl.artifacts.doomed"


class ArtifactKind(StrEnum):
    """What an artifact row holds; the value is what `artifacts.kind` stores."""

    POLICY = "policy"  # the trained weights (safetensors, learn.files)
    CHECKPOINT = "checkpoint"  # a run's rolling, resumable state
    EPISODE = "episode"  # one recorded validation episode (cogrl-episode/1 .npz)
    PICTURE = "picture"  # its trajectory drawn, PNG and SVG
    ATTENTION = "attention"  # CBAM's spatial attention over that episode (cogrl-attention/1)
    ONNX = "onnx"  # the exported policy (learn/contract.py)
    TORCHSCRIPT = "torchscript"  # the same, as TorchScript
    EXPORT_ERROR = "export_error"  # why the export failed, instead of the files


class ArtifactCorrupt(StoreError):
    """The bytes read do not hash to the row's sha256."""


@dataclass(frozen=True)
class Staged:
    """Bytes put in the store under a new key, not yet named by a row (see `stage`)."""

    key: str
    size: int
    sha256: str
    store: ArtifactStore  # where it went (and where a cleanup deletes it)


def artifact_kinds(session: Session, run_id: str) -> set[str]:
    """The kinds of artifact a run stored (policy, picture, episode, attention, ...)."""
    return set(session.scalars(select(Artifact.kind).where(Artifact.run_id == run_id).distinct()))


def new_key(kind: str, owner: str | None, filename: str, ident: str | None = None) -> str:
    """A key used once: kind/run (or job)/uuid, with the file's extension for whoever browses
    the bucket. `ident` instead of the uuid: a row's own id, so that moving its bytes again
    writes the same key (app.artifacts.moving)."""
    suffix = "".join(c for c in Path(filename).suffix.lower() if c.isalnum() or c == ".")[:16]
    return f"{kind}/{(owner or 'none')[:32]}/{ident or new_id()}{suffix}"


def stage(kind: str, owner: str | None, filename: str, content: bytes) -> Staged:
    """Put bytes in the store under a new key before the transaction that names it, so that no
    transaction (nor a row lock) is held while they upload. A staged object that no row comes to
    name must be `discard`ed."""
    key, store = new_key(kind, owner, filename), get_store()
    store.put(key, content)
    return Staged(key, len(content), hashlib.sha256(content).hexdigest(), store)


def discard(staged: Staged) -> None:
    _delete_quietly([(staged.store, staged.key)])


def save_artifact(
    session: Session,
    *,
    kind: ArtifactKind,
    content: bytes | Staged,
    filename: str,
    media_type: str,
    job_id: str | None,
    run_id: str | None,
    artifact_id: str | None = None,
) -> Artifact:
    """Create an artifact, or point an existing one (a run's rolling checkpoint) at new bytes:
    under a new key, the old object deleted once the change commits."""
    staged = (
        content if isinstance(content, Staged) else stage(kind, run_id or job_id, filename, content)
    )
    _written(session).append((staged.store, staged.key))
    art = session.get(Artifact, artifact_id) if artifact_id else None
    if art is None:
        art = Artifact(
            kind=kind,
            filename=filename,
            media_type=media_type,
            job_id=job_id,
            run_id=run_id,
            key=staged.key,
            content=None,
            size=staged.size,
            sha256=staged.sha256,
        )
        session.add(art)
    else:
        if art.key is not None:
            _doomed(session).append((get_store(), art.key))
        art.key, art.content, art.size, art.sha256 = staged.key, None, staged.size, staged.sha256
        art.created_at = utcnow()
    session.flush()
    return art


def rewrite_artifact(
    session: Session, art: Artifact, content: bytes, filename: str | None = None
) -> None:
    """Replace an artifact's bytes (a policy converted to another format): a new key, the old
    object deleted once the change commits."""
    filename = art.filename = filename or art.filename
    save_artifact(
        session,
        kind=ArtifactKind(art.kind),
        content=content,
        filename=filename,
        media_type=art.media_type,
        job_id=art.job_id,
        run_id=art.run_id,
        artifact_id=art.id,
    )


def delete_artifacts(session: Session, arts: Iterable[Artifact]) -> int:
    """Delete rows; their objects go once the deletion commits."""
    count = 0
    for art in arts:
        if art.key is not None:
            _doomed(session).append((get_store(), art.key))
        session.delete(art)
        count += 1
    session.flush()
    return count


def newest_run_artifact(
    session: Session, run_id: str, kind: ArtifactKind, media_type: str | None = None
) -> Artifact | None:
    """The newest artifact of this kind that a run stored (a retried run may store twice)."""
    query = select(Artifact).where(Artifact.run_id == run_id, Artifact.kind == kind)
    if media_type is not None:
        query = query.where(Artifact.media_type == media_type)
    return session.scalars(query.order_by(Artifact.created_at.desc()).limit(1)).first()


# --- reading --------------------------------------------------------------------------------


def artifact_bytes(art: Artifact) -> bytes:
    """All of an artifact's bytes, from the store (or the row, for one not moved yet), checked
    against its sha256: ArtifactCorrupt when they differ, ObjectMissing when they are gone."""
    if art.key is not None:
        data = get_store().get(art.key)
    elif art.content is not None:
        data = bytes(art.content)
    else:
        raise ObjectMissing(f"artifact {art.id}")
    if hashlib.sha256(data).hexdigest() != art.sha256:
        raise ArtifactCorrupt(
            f"artifact {art.id} ({art.key or 'in its row'}): its {len(data)} bytes do not match "
            "the sha256 recorded when it was written"
        )
    return data


@dataclass(frozen=True)
class Blob:
    """What a download needs of a row, read while its session is open: the stream outlives it."""

    id: str
    key: str | None
    content: bytes | None
    size: int
    sha256: str
    media_type: str
    filename: str

    @classmethod
    def of(cls, art: Artifact) -> Blob:
        content = bytes(art.content) if art.key is None and art.content is not None else None
        return cls(art.id, art.key, content, art.size, art.sha256, art.media_type, art.filename)


def artifact_stream(blob: Blob, start: int = 0, end: int | None = None) -> Iterator[bytes]:
    """The bytes [start, end) of an artifact in chunks (end None: to its end). The object is
    opened before this returns, so a missing one raises here, before any byte is sent; a read of
    the whole file is hashed as it goes and raises ArtifactCorrupt after its last chunk when the
    sha256 differs (the answer is cut short: a client sees fewer bytes than Content-Length)."""
    end = blob.size if end is None else end
    if blob.key is not None:
        chunks = get_store().open_range(blob.key, start, end)
    elif blob.content is not None:
        view = memoryview(blob.content)[start:end]
        chunks = (bytes(view[i : i + CHUNK]) for i in range(0, len(view), CHUNK))
    else:
        raise ObjectMissing(f"artifact {blob.id}")
    if start == 0 and end == blob.size:
        return _verified(chunks, blob)
    return chunks


def _verified(chunks: Iterator[bytes], blob: Blob) -> Iterator[bytes]:
    digest, size = hashlib.sha256(), 0
    for chunk in chunks:
        digest.update(chunk)
        size += len(chunk)
        yield chunk
    if size != blob.size or digest.hexdigest() != blob.sha256:
        log.error(
            "artifact %s (%s) does not match its sha256; the answer was cut", blob.id, blob.key
        )
        raise ArtifactCorrupt(f"artifact {blob.id} does not match its sha256")


# --- keeping the store and the rows in step ---------------------------------------------------


# (store, key) pairs: a cleanup deletes from the store that was current when the change was made.
_Objects = list[tuple[ArtifactStore, str]]


def _written(session: Session) -> _Objects:
    return session.info.setdefault(_WRITTEN, [])


def _doomed(session: Session) -> _Objects:
    return session.info.setdefault(_DOOMED, [])


def _delete_quietly(objects: _Objects) -> None:
    """Best effort: an object left behind costs space, never a read (no row names it)."""
    for store, key in objects:
        try:
            store.delete(key)
        except StoreError as exc:
            log.warning("artifact object %s left in the store: %s", key, exc)


@event.listens_for(Session, "before_commit")
def _before_commit(session: Session) -> None:
    if session.in_nested_transaction():  # a savepoint: the outer transaction decides
        return
    written = session.info.pop(_WRITTEN, None)
    if written:
        session.info.setdefault(_COMMITTING, []).extend(written)


@event.listens_for(Session, "after_commit")
def _after_commit(session: Session) -> None:
    if session.in_nested_transaction():
        return
    session.info.pop(_WRITTEN, None)  # named by committed rows now: kept
    session.info.pop(_COMMITTING, None)
    _delete_quietly(session.info.pop(_DOOMED, None) or [])


@event.listens_for(Session, "after_transaction_end")
def _after_transaction_end(session: Session, transaction: SessionTransaction) -> None:
    if transaction.parent is not None or transaction.nested:
        return
    # The outermost transaction ended without a commit (after_commit took the lists otherwise).
    # What it meant to delete is still named; what it wrote is named by no row, unless a commit
    # was under way when it failed, which may have landed: those objects are kept.
    session.info.pop(_DOOMED, None)
    uncertain = session.info.pop(_COMMITTING, None)
    if uncertain:
        log.warning("a commit failed after writing %d artifact object(s); kept", len(uncertain))
    _delete_quietly(session.info.pop(_WRITTEN, None) or [])
