"""What a run stores: policies, checkpoints, episodes, pictures and exports, as rows of
`artifacts` (see docs/decisions.md, "Artifacts live in the database")."""

from __future__ import annotations

import hashlib
from enum import StrEnum

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.models import (
    Artifact,
)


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


def artifact_kinds(session: Session, run_id: str) -> set[str]:
    """The kinds of artifact a run stored (policy, picture, episode, attention, ...)."""
    return set(session.scalars(select(Artifact.kind).where(Artifact.run_id == run_id).distinct()))


def save_artifact(
    session: Session,
    *,
    kind: ArtifactKind,
    content: bytes,
    filename: str,
    media_type: str,
    job_id: str | None,
    run_id: str | None,
    artifact_id: str | None = None,
) -> Artifact:
    """Create an artifact, or overwrite one in place (a run's rolling checkpoint)."""
    digest = hashlib.sha256(content).hexdigest()
    art = session.get(Artifact, artifact_id) if artifact_id else None
    if art is None:
        art = Artifact(
            kind=kind,
            filename=filename,
            media_type=media_type,
            job_id=job_id,
            run_id=run_id,
            content=content,
            size=len(content),
            sha256=digest,
        )
        session.add(art)
    else:
        art.content, art.size, art.sha256, art.created_at = content, len(content), digest, utcnow()
    session.flush()
    return art


def newest_run_artifact(
    session: Session, run_id: str, kind: ArtifactKind, media_type: str | None = None
) -> Artifact | None:
    """The newest artifact of this kind that a run stored (a retried run may store twice)."""
    query = select(Artifact).where(Artifact.run_id == run_id, Artifact.kind == kind)
    if media_type is not None:
        query = query.where(Artifact.media_type == media_type)
    return session.scalars(query.order_by(Artifact.created_at.desc()).limit(1)).first()
