"""Reads of jobs and their runs that the API and the dashboard share."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import (
    Job,
    Run,
    RunMetric,
)
from app.pagination import Keyset, Listing, paginate

# --- jobs and runs -----------------------------------------------------------------------------


JOBS = Keyset(Job.created_at, Job.id, time_desc=True, id_desc=True)


def list_jobs(
    session: Session,
    limit: int,
    offset: int,
    owner: str | None = None,
    status: str | None = None,
    cursor: str | None = None,
) -> Listing[Job]:
    """Jobs newest first; `owner` None lists everyone's (an admin)."""
    q = select(Job)
    if owner is not None:
        q = q.where(Job.owner == owner)
    if status is not None:
        q = q.where(Job.status == status)
    return paginate(session, q, JOBS, limit, offset, cursor)


def restart_curves(session: Session, job_id: str) -> list[tuple[int, list[dict[str, Any]]]]:
    """(restart, learning curve) of each of a job's runs, in restart order."""
    rows = session.execute(
        select(Run.restart, Run.curve).where(Run.job_id == job_id).order_by(Run.restart)
    ).all()
    return [(restart, list(curve or [])) for restart, curve in rows]


def restart_metrics(session: Session, job_id: str) -> list[tuple[int, list[RunMetric]]]:
    """(restart, its metric series oldest first) of each of a job's runs, in restart order:
    two queries, whatever the number of runs."""
    runs = session.execute(
        select(Run.id, Run.restart).where(Run.job_id == job_id).order_by(Run.restart)
    ).all()
    rows = session.scalars(
        select(RunMetric)
        .where(RunMetric.run_id.in_([run_id for run_id, _ in runs]))
        .order_by(RunMetric.run_id, RunMetric.id)
    ).all()
    by_run: dict[str, list[RunMetric]] = {}
    for row in rows:
        by_run.setdefault(row.run_id, []).append(row)
    return [(restart, by_run.get(run_id, [])) for run_id, restart in runs]
