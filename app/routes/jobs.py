"""The online process over REST: submit, watch, list and cancel jobs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Response
from fastapi import status as http

from app import jobs as service
from app import queue
from app.deps import Limit, Offset, SessionDep
from app.errors import not_found
from app.models import JOB_STATUSES, Job, Run
from app.schemas import JobIn, JobOut, Page

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


@router.post("", status_code=http.HTTP_202_ACCEPTED, response_model=JobOut, operation_id="submit_job")
def submit_job(body: JobIn, session: SessionDep, response: Response) -> dict:
    """Perceive, extract features, select (a*, lambda*), and queue the job's restarts."""
    job = service.create_job(session, body)
    run_ids = [r.id for r in job.runs]
    session.commit()  # enqueue only after the rows exist
    try:
        for run_id in run_ids:
            queue.dispatch(run_id)
    except Exception as exc:
        job.status, job.error = "failed", f"broker unreachable at submit, nothing was queued: {type(exc).__name__}"
        for run in job.runs:
            run.status = "failed"
        session.commit()
        raise HTTPException(http.HTTP_503_SERVICE_UNAVAILABLE, "the job queue is unreachable; try again shortly",
                            headers={"Retry-After": "5"}) from exc
    service.mark_dispatched(session, run_ids)
    session.commit()
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return service.job_view(job)


@router.get("", response_model=Page, operation_id="list_jobs")
def list_jobs(session: SessionDep, limit: Limit = 20, offset: Offset = 0, status: Annotated[str | None, Query(alias="status", max_length=16)] = None) -> dict:
    """Jobs, newest first."""
    if status is not None and status not in JOB_STATUSES:
        raise HTTPException(422, f"status must be one of {', '.join(JOB_STATUSES)}")
    rows, total = service.list_jobs(session, limit, offset, status=status)
    return {"items": [service.job_view(j) for j in rows], "total": total, "limit": limit, "offset": offset}


def _job(session: SessionDep, job_id: str) -> Job:
    job = session.get(Job, job_id) if len(job_id) <= 64 else None
    if job is None:
        raise not_found("job", job_id)
    return job


@router.get("/{job_id}", response_model=JobOut, operation_id="get_job")
def get_job(job_id: str, session: SessionDep) -> dict:
    """Status, live progress and, at the end, the result."""
    job = _job(session, job_id)
    session.refresh(job)
    for run in job.runs:
        session.refresh(run)
    return service.job_view(job)


@router.get("/{job_id}/curves", operation_id="get_job_curves")
def get_job_curves(job_id: str, session: SessionDep) -> dict:
    """Learning curves of every restart (validation success and reward against env steps)."""
    job = _job(session, job_id)
    runs = session.query(Run).filter(Run.job_id == job.id).order_by(Run.restart).all()
    return {"job_id": job.id, "restarts": [{"restart": r.restart, "curve": r.curve or []} for r in runs]}


@router.post("/{job_id}/cancel", response_model=JobOut, operation_id="cancel_job")
def cancel_job(job_id: str, session: SessionDep) -> dict:
    """Cancel: queued restarts stop now, running ones at their next progress report."""
    job = service.cancel_job(session, _job(session, job_id))
    session.commit()
    session.refresh(job)
    return service.job_view(job)
