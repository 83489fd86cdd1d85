"""The offline self-learning process over REST: start a cycle, watch it, list them, cancel one."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Response
from fastapi import status as http
from sqlalchemy import func, select

from app.auth import Admin, Reader
from app.cognition import self_learning as service
from app.db import by_id
from app.deps import Limit, Offset, SessionDep
from app.errors import AUTH_RESPONSES, BODY_RESPONSES, NOT_FOUND, ErrorOut, conflict, not_found
from app.models import CaseResult, Cycle, Job
from app.schemas import CycleIn, Page

router = APIRouter(prefix="/v1/self-learning/runs", tags=["self-learning"], responses=AUTH_RESPONSES)


def actor_of(principal: Any) -> str:
    return principal.key_id or "local"


def cycle_view(session: SessionDep, cycle: Cycle) -> dict[str, Any]:
    """The cycle's record: what it sampled, tried (each candidate's job and outcome), kept and why."""
    ids = [c.job_id for c in cycle.candidates if c.job_id]
    statuses = dict(session.execute(select(Job.id, Job.status).where(Job.id.in_(ids))).all())
    results = {r.job_id: r for r in session.scalars(select(CaseResult).where(CaseResult.job_id.in_(ids)))}
    tried = []
    for c in cycle.candidates:
        r = results.get(c.job_id)
        tried.append({
            "position": c.position, "case_id": c.case_id, "source": c.source, "why": c.why, "algorithm": c.algorithm,
            "hyperparameters": c.hyperparameters, "job_id": c.job_id, "job_status": statuses.get(c.job_id),
            "outcome": r.outcome if r else None, "reason": r.reason if r else None,
            "score": {"mean": r.score, "std": r.score_std, "restarts": r.restarts} if r else None,
        })
    return {
        "id": cycle.id, "status": cycle.status, "trigger": cycle.trigger, "actor": cycle.actor, "plan": cycle.plan,
        "budget": {"env_steps": cycle.budget_env_steps}, "spent_env_steps": cycle.spent_env_steps,
        "sampled": cycle.sampled, "tried": tried, "kept": cycle.kept, "summary": cycle.summary, "error": cycle.error,
        "created_at": cycle.created_at, "finished_at": cycle.finished_at,
    }


def _cycle(session: SessionDep, cycle_id: str) -> Cycle:
    cycle = by_id(session, Cycle, cycle_id)
    if cycle is None:
        raise not_found("self-learning cycle", cycle_id[:64])
    session.refresh(cycle)
    return cycle


@router.post("", status_code=http.HTTP_202_ACCEPTED, operation_id="start_self_learning_cycle",
             responses={**BODY_RESPONSES, 409: {"model": ErrorOut, "description": "a cycle is already under way"}})
def start_cycle(session: SessionDep, principal: Admin, response: Response,
                body: CycleIn | None = Body(None)) -> dict[str, Any]:
    """Start a self-learning cycle now (admin): sample cases, queue their candidates as jobs; 409 while one runs."""
    plan = service.make_plan(body)
    try:
        cycle, run_ids = service.start_cycle(session, plan=plan, trigger="api", actor=actor_of(principal))
    except service.CycleBusy as exc:
        raise conflict(f"a self-learning cycle is already under way: {exc}") from exc
    session.commit()  # send only after the rows exist
    service.send_runs(session, run_ids)
    response.headers["Location"] = f"/v1/self-learning/runs/{cycle.id}"
    return cycle_view(session, cycle)


@router.get("", response_model=Page, operation_id="list_self_learning_cycles")
def list_cycles(session: SessionDep, _: Reader, limit: Limit = 20, offset: Offset = 0) -> dict[str, Any]:
    """Self-learning cycles, newest first."""
    total = session.scalar(select(func.count()).select_from(Cycle)) or 0
    rows = session.scalars(select(Cycle).order_by(Cycle.created_at.desc(), Cycle.id).limit(limit).offset(offset)).all()
    return {"items": [cycle_view(session, c) for c in rows], "total": total, "limit": limit, "offset": offset}


@router.get("/{cycle_id}", operation_id="get_self_learning_cycle", responses=NOT_FOUND)
def get_cycle(cycle_id: str, session: SessionDep, _: Reader) -> dict[str, Any]:
    """One cycle: sampled cases and why, every candidate with its job and outcome, what was kept and why."""
    return cycle_view(session, _cycle(session, cycle_id))


@router.post("/{cycle_id}/cancel", operation_id="cancel_self_learning_cycle", responses=NOT_FOUND)
def cancel_cycle(cycle_id: str, session: SessionDep, principal: Admin) -> dict[str, Any]:
    """Cancel a running cycle (admin): its open candidate jobs are cancelled, the finished ones stay filed."""
    cycle = _cycle(session, cycle_id)
    if cycle.status == "running":
        service.cancel_cycle(session, cycle, actor_of(principal))
        session.commit()
    return cycle_view(session, cycle)
