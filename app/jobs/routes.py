"""The online process over REST: submit, watch, list and cancel jobs. A key sees only its own."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Response
from fastapi import status as http
from sqlalchemy.orm import Session

from app.auth.service import Reader, Submitter
from app.db import in_thread
from app.deps import Cursor, Limit, Offset, SessionDep
from app.http_errors import AUTH_RESPONSES, BODY_RESPONSES, NOT_FOUND, QUERY_RESPONSES, Problem
from app.jobs import idempotency, service
from app.jobs import queries as job_queries
from app.jobs.schemas import (
    CurvesOut,
    JobIn,
    JobOut,
    MetricPoint,
    MetricsOut,
    RestartMetrics,
)
from app.models import JobStatusName
from app.pagination import Page
from app.routing import JsonRoute
from app.settings import get_settings

router = APIRouter(
    prefix="/v1/jobs", tags=["jobs"], responses=AUTH_RESPONSES, route_class=JsonRoute
)


IdempotencyHeader = Annotated[
    str | None,
    Header(
        alias=idempotency.HEADER,
        max_length=idempotency.MAX_KEY_LENGTH,
        description="any unique string (a UUID): the same key and body within 24 h answer the same job, "
        "once; the same key with another body is a 409",
    ),
]


@router.post(
    "",
    status_code=http.HTTP_202_ACCEPTED,
    response_model=JobOut,
    operation_id="submit_job",
    responses={
        **BODY_RESPONSES,
        409: {"model": Problem, "description": "Idempotency-Key reused with another body"},
    },
)
async def submit_job(
    body: JobIn,
    session: SessionDep,
    principal: Submitter,
    response: Response,
    idempotency_key: IdempotencyHeader = None,
) -> JobOut:
    """Perceive, extract features, select (a*, lambda*), and queue the job's restarts.

    202 means the job's rows are committed: it will run. If the broker is down the restarts wait
    in the database and the reaper sends them once it is back. With an `Idempotency-Key` a
    repeated request answers the first one's job (header `Idempotent-Replayed: true`)."""

    def submit(s: Session) -> tuple[JobOut, bool]:
        if idempotency_key is None:
            job = service.create_job(
                s, body.submission(), owner=principal.key_id, viewer=principal, stamped=True
            )
            s.commit()  # enqueue only after the rows exist
            created = True
        else:
            digest = idempotency.body_hash(body)
            job, created = idempotency.submit(
                s, body.submission(), digest, principal, idempotency_key
            )
        if created:
            service.send_new_runs(s, job)
        else:
            s.refresh(job)
            for run in job.runs:
                s.refresh(run)
        return JobOut.of(job), not created

    # Async, with the whole submit in one thread hop (app.db.in_thread): its reads, its one
    # commit and the broker's send.
    out, replayed = await in_thread(session, submit)
    if replayed:
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = f"/v1/jobs/{out.id}"
    return out


@router.get("", response_model=Page[JobOut], operation_id="list_jobs", responses=QUERY_RESPONSES)
def list_jobs(
    session: SessionDep,
    principal: Reader,
    limit: Limit = 20,
    offset: Offset = 0,
    cursor: Cursor = None,
    status: Annotated[JobStatusName | None, Query()] = None,
) -> Page[JobOut]:
    """Jobs, newest first (a key's own; an admin's: all)."""
    page = job_queries.list_jobs(session, limit, offset, principal.owner, status, cursor)
    return Page[JobOut].of(page, [JobOut.of(j) for j in page.items], limit, offset)


@router.get("/{job_id}", response_model=JobOut, operation_id="get_job", responses=NOT_FOUND)
async def get_job(job_id: str, session: SessionDep, principal: Reader) -> JobOut:
    """Status, live progress and, at the end, the result."""
    # Async, with its read in one thread hop (app.db.in_thread): the route clients poll.
    return await in_thread(
        session,
        lambda s: JobOut.of(service.get_job_for(s, principal, job_id, fresh=True)),
        read_only=True,  # the job and its runs are one statement (find_job_for)
    )


@router.get(
    "/{job_id}/curves", response_model=CurvesOut, operation_id="get_job_curves", responses=NOT_FOUND
)
def get_job_curves(job_id: str, session: SessionDep, principal: Reader) -> dict:
    """Learning curves of every restart (validation success and reward against env steps)."""
    job = service.get_job_for(session, principal, job_id)
    return {
        "job_id": job.id,
        "restarts": [
            {"restart": r, "curve": c} for r, c in job_queries.restart_curves(session, job.id)
        ],
    }


@router.get(
    "/{job_id}/metrics",
    response_model=MetricsOut,
    operation_id="get_job_metrics",
    responses=NOT_FOUND,
)
def get_job_metrics(job_id: str, session: SessionDep, principal: Reader) -> MetricsOut:
    """Every restart's training metrics as series (loss, epsilon, ... against env steps): a
    point per kept report, at most every COGRL_METRICS_EVERY_S and at every curve point."""
    job = service.get_job_for(session, principal, job_id)
    return MetricsOut(
        job_id=job.id,
        every_s=get_settings().metrics_every_s,
        restarts=[
            RestartMetrics(
                restart=restart,
                series=[
                    MetricPoint(
                        env_steps=m.env_steps, updates=m.updates, wall_s=m.wall_s, values=m.values
                    )
                    for m in rows
                ],
            )
            for restart, rows in job_queries.restart_metrics(session, job.id)
        ],
    )


@router.post(
    "/{job_id}/cancel", response_model=JobOut, operation_id="cancel_job", responses=NOT_FOUND
)
def cancel_job(job_id: str, session: SessionDep, principal: Submitter) -> JobOut:
    """Cancel: queued restarts stop now, running ones at their next progress report."""
    job = service.cancel_job(session, service.get_job_for(session, principal, job_id))
    session.commit()
    session.refresh(job)
    return JobOut.of(job)
