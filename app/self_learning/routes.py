"""The offline self-learning process over REST: start a cycle, watch it, list them, cancel one."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Response
from fastapi import status as http

from app.auth.service import Admin, Reader
from app.db import by_id
from app.deps import Cursor, Limit, Offset, SessionDep
from app.errors import Conflict, NotFound
from app.http_errors import AUTH_RESPONSES, BODY_RESPONSES, NOT_FOUND, QUERY_RESPONSES, Problem
from app.jobs import service as jobs
from app.models import Cycle, CycleStatus
from app.pagination import Page
from app.routing import JsonRoute
from app.self_learning import queries as cycle_queries
from app.self_learning import service
from app.self_learning.schemas import CycleIn, CycleOut
from app.self_learning.service import cycle_view

router = APIRouter(
    prefix="/v1/self-learning/runs",
    tags=["self-learning"],
    responses=AUTH_RESPONSES,
    route_class=JsonRoute,
)


def actor_of(principal: Any) -> str:
    return principal.key_id or "local"


def _cycle(session: SessionDep, cycle_id: str) -> Cycle:
    cycle = by_id(session, Cycle, cycle_id)
    if cycle is None:
        raise NotFound("self-learning cycle", cycle_id[:64])
    session.refresh(cycle)
    return cycle


@router.post(
    "",
    status_code=http.HTTP_202_ACCEPTED,
    response_model=CycleOut,
    operation_id="start_self_learning_cycle",
    responses={
        **BODY_RESPONSES,
        409: {"model": Problem, "description": "a cycle is already under way"},
    },
)
def start_cycle(
    session: SessionDep, principal: Admin, response: Response, body: CycleIn | None = Body(None)
) -> CycleOut:
    """Start a self-learning cycle now (admin): sample cases, queue their candidates as jobs; 409 while one runs."""
    plan = service.make_plan(body)
    try:
        cycle, run_ids = service.start_cycle(
            session, plan=plan, trigger="api", actor=actor_of(principal)
        )
    except service.CycleBusy as exc:
        raise Conflict(f"a self-learning cycle is already under way: {exc}") from exc
    session.commit()  # send only after the rows exist
    jobs.send_runs(session, run_ids)
    response.headers["Location"] = f"/v1/self-learning/runs/{cycle.id}"
    return cycle_view(session, cycle)


@router.get(
    "",
    response_model=Page[CycleOut],
    operation_id="list_self_learning_cycles",
    responses=QUERY_RESPONSES,
)
def list_cycles(
    session: SessionDep, _: Reader, limit: Limit = 20, offset: Offset = 0, cursor: Cursor = None
) -> Page[CycleOut]:
    """Self-learning cycles, newest first."""
    page = cycle_queries.list_cycles(session, limit, offset, cursor)
    return Page[CycleOut].of(page, [cycle_view(session, c) for c in page.items], limit, offset)


@router.get(
    "/{cycle_id}",
    response_model=CycleOut,
    operation_id="get_self_learning_cycle",
    responses=NOT_FOUND,
)
def get_cycle(cycle_id: str, session: SessionDep, _: Reader) -> CycleOut:
    """One cycle: sampled cases and why, every candidate with its job and outcome, what was kept and why."""
    return cycle_view(session, _cycle(session, cycle_id))


@router.post(
    "/{cycle_id}/cancel",
    response_model=CycleOut,
    operation_id="cancel_self_learning_cycle",
    responses=NOT_FOUND,
)
def cancel_cycle(cycle_id: str, session: SessionDep, principal: Admin) -> CycleOut:
    """Cancel a running cycle (admin): its open candidate jobs are cancelled, the finished ones stay filed."""
    cycle = _cycle(session, cycle_id)
    if cycle.status == CycleStatus.RUNNING:
        service.cancel_cycle(session, cycle, actor_of(principal))
        session.commit()
    return cycle_view(session, cycle)
