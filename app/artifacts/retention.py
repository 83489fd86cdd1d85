"""What the artifact store keeps, and pruning the rest (beat's housekeeping, `cogrl artifacts
prune`).

- A run's checkpoint is only for resuming it: once the run is over (succeeded, failed,
  cancelled) it is deleted, object and row. (A run that succeeds or is cancelled deletes its own
  at once; this catches the failed ones, and any left from before.)
- Policies are never pruned: the library and job results point to them (a case's incumbent,
  every result of a case, every restart of a job's result), warm starts start from them, and
  their exports serve `act`.
- With `COGRL_RETENTION_DAYS` set, the recordings of old runs go too: the episodes, trajectory
  pictures and attention maps of runs whose job is over and was created more than that many
  days ago, unless a case points to the run: its policy is the one a result of the case (the
  incumbent or any other) filed, which the case's page shows. A job's other restarts, and
  cancelled jobs, lose theirs. Unset: kept.

Each batch is one transaction; objects go once it has committed (app.artifacts.service)."""

from __future__ import annotations

from collections.abc import Collection
from datetime import datetime, timedelta

from sqlalchemy import Select, or_, select
from sqlalchemy.orm import Session, defer

from app.artifacts.service import ArtifactKind, delete_artifacts
from app.db import utcnow
from app.models import TERMINAL, Artifact, CaseResult, Job, PolicyRecord, Run

RECORDINGS = (ArtifactKind.EPISODE, ArtifactKind.PICTURE, ArtifactKind.ATTENTION)


# A row not moved to the store yet holds its bytes (up to 512 MiB a checkpoint): pruning counts
# and deletes rows, so it never loads them.
_ROWS = select(Artifact).options(defer(Artifact.content))


def finished_checkpoints() -> Select[Artifact]:
    """Checkpoints whose run is over, or gone."""
    return (
        _ROWS.outerjoin(Run, Run.id == Artifact.run_id)
        .where(Artifact.kind == ArtifactKind.CHECKPOINT)
        .where(or_(Run.id.is_(None), Run.status.in_(TERMINAL)))
    )


def old_recordings(cutoff: datetime) -> Select[Artifact]:
    """Episodes, pictures and attention maps of runs whose job is over and was created before
    `cutoff` (those a case points to among them: `runs_cases_point_to`)."""
    return (
        _ROWS.join(Job, Job.id == Artifact.job_id)
        .where(Artifact.kind.in_(RECORDINGS))
        .where(Job.status.in_(TERMINAL), Job.created_at < cutoff)
    )


def runs_cases_point_to(session: Session, job_ids: Collection[str]) -> set[str]:
    """Of these jobs' runs, those whose policy a case's result filed (the job's result names
    its best restart's policy; every result a case keeps names its job)."""
    rows = session.execute(
        select(Job.result)
        .join(CaseResult, CaseResult.job_id == Job.id)
        .where(Job.id.in_(list(job_ids)))
    ).all()
    policies = {pid for (result,) in rows if (pid := (result or {}).get("policy_id"))}
    if not policies:
        return set()
    return set(
        session.scalars(select(PolicyRecord.run_id).where(PolicyRecord.id.in_(list(policies))))
    )


def prune(
    session: Session,
    *,
    retention_days: float | None = None,
    now: datetime | None = None,
    batch: int = 500,
) -> dict[str, int]:
    """Delete what is no longer kept, committing a batch at a time; counts by kind, and bytes."""
    counts: dict[str, int] = {"checkpoint": 0, "episode": 0, "picture": 0, "attention": 0}
    counts["bytes"] = 0
    queries = [(finished_checkpoints(), False)]
    if retention_days is not None:
        cutoff = (now or utcnow()) - timedelta(days=retention_days)
        queries.append((old_recordings(cutoff), True))
    for query, spare_cases in queries:
        after = ""  # ids in order, so the rows kept are passed over once
        while True:
            found = list(
                session.scalars(query.where(Artifact.id > after).order_by(Artifact.id).limit(batch))
            )
            if not found:
                break
            after = found[-1].id
            kept = (
                runs_cases_point_to(session, {a.job_id for a in found if a.job_id})
                if spare_cases
                else set()
            )
            doomed = [a for a in found if a.run_id not in kept]
            for art in doomed:
                counts[art.kind] += 1
                counts["bytes"] += art.size
            delete_artifacts(session, doomed)
            session.commit()
    return counts
