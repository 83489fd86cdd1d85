"""The online process over REST: submit, watch, list and cancel jobs. A key sees only its own."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Header, Query, Response
from fastapi import status as http

from app import idempotency
from app import jobs as service
from app.auth import Principal, Reader, Submitter
from app.db import by_id
from app.deps import Limit, Offset, SessionDep
from app.errors import AUTH_RESPONSES, BODY_RESPONSES, NOT_FOUND, QUERY_RESPONSES, ErrorOut, not_found
from app.models import JOB_STATUSES, Job, Run
from app.schemas import JobIn, JobOut, Page

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=AUTH_RESPONSES)
JobStatus = Literal[JOB_STATUSES]  # type: ignore[valid-type]


IdempotencyHeader = Annotated[str | None, Header(
    alias=idempotency.HEADER, max_length=idempotency.MAX_KEY_LENGTH,
    description="any unique string (a UUID): the same key and body within 24 h answer the same job, "
                "once; the same key with another body is a 409")]


@router.post("", status_code=http.HTTP_202_ACCEPTED, response_model=JobOut, operation_id="submit_job",
             responses={**BODY_RESPONSES, 409: {"model": ErrorOut, "description": "Idempotency-Key reused with another body"}})
def submit_job(body: JobIn, session: SessionDep, principal: Submitter, response: Response,
               idempotency_key: IdempotencyHeader = None) -> dict:
    """Perceive, extract features, select (a*, lambda*), and queue the job's restarts.

    202 means the job's rows are committed: it will run. If the broker is down the restarts wait
    in the database and the reaper sends them once it is back. With an `Idempotency-Key` a
    repeated request answers the first one's job (header `Idempotent-Replayed: true`)."""
    if idempotency_key is None:
        job = service.create_job(session, body, owner=principal.key_id)
        session.commit()  # enqueue only after the rows exist
        created = True
    else:
        job, created = idempotency.submit(session, body, principal, idempotency_key)
    if created:
        service.send_runs(session, [r.id for r in job.runs])
    else:
        session.refresh(job)
        for run in job.runs:
            session.refresh(run)
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return service.job_view(job)


@router.get("", response_model=Page, operation_id="list_jobs", responses=QUERY_RESPONSES)
def list_jobs(session: SessionDep, principal: Reader, limit: Limit = 20, offset: Offset = 0,
              status: Annotated[JobStatus | None, Query()] = None) -> dict:
    """Jobs, newest first (a key's own; an admin's: all)."""
    rows, total = service.list_jobs(session, limit, offset, owner=principal.owner, status=status)
    return {"items": [service.job_view(j) for j in rows], "total": total, "limit": limit, "offset": offset}


def _job(session: SessionDep, job_id: str, principal: Principal) -> Job:
    """The job, if this caller may see it; another key's job is as absent as a missing one."""
    job = by_id(session, Job, job_id)
    if job is None or not principal.owns(job.owner):
        raise not_found("job", job_id[:64])
    return job


@router.get("/{job_id}", response_model=JobOut, operation_id="get_job", responses=NOT_FOUND)
def get_job(job_id: str, session: SessionDep, principal: Reader) -> dict:
    """Status, live progress and, at the end, the result."""
    job = _job(session, job_id, principal)
    session.refresh(job)
    for run in job.runs:
        session.refresh(run)
    return service.job_view(job)


@router.get("/{job_id}/curves", operation_id="get_job_curves", responses=NOT_FOUND)
def get_job_curves(job_id: str, session: SessionDep, principal: Reader) -> dict:
    """Learning curves of every restart (validation success and reward against env steps)."""
    job = _job(session, job_id, principal)
    runs = session.query(Run).filter(Run.job_id == job.id).order_by(Run.restart).all()
    return {"job_id": job.id, "restarts": [{"restart": r.restart, "curve": r.curve or []} for r in runs]}


@router.post("/{job_id}/cancel", response_model=JobOut, operation_id="cancel_job", responses=NOT_FOUND)
def cancel_job(job_id: str, session: SessionDep, principal: Submitter) -> dict:
    """Cancel: queued restarts stop now, running ones at their next progress report."""
    job = service.cancel_job(session, _job(session, job_id, principal))
    session.commit()
    session.refresh(job)
    return service.job_view(job)
