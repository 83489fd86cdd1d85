"""The memory module: the case library (read, and curated by admins), the algorithm registry, the presets."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from sqlalchemy import func, select

from app import jobs, specs
from learn import registry
from app.auth import Admin, Reader, Submitter
from app.cognition import curation
from app.cognition.control import select_configuration
from app.cognition.library import history
from app.db import by_id
from app.deps import Limit, Offset, SessionDep
from app.errors import AUTH_RESPONSES, BODY_RESPONSES, NOT_FOUND, QUERY_RESPONSES, not_found
from app.models import Case
from app.schemas import CaseOut, Page, QuarantineIn, Recommendation, RecommendationIn
from sim.spec import PRESETS

router = APIRouter(prefix="/v1", tags=["library"], responses=AUTH_RESPONSES)

SortKey = Literal["updated", "score", "n_agents", "created"]


def case_view(case: Case) -> dict:
    return {
        "id": case.id,
        "spec": {"id": case.spec.id, "hash": case.spec.hash, "kind": case.spec.kind, "body": case.spec.body},
        "feature_version": case.feature_version, "features": case.features, "algorithm": case.algorithm,
        "hyperparameters": case.hyperparameters, "score": case.score, "score_std": case.score_std,
        "score_lower": case.score_lower, "best_result_id": case.best_result_id, "metrics": case.metrics, "restarts": case.restarts, "origin": case.origin, "status": case.status,
        "created_at": case.created_at, "updated_at": case.updated_at, "improved_at": case.improved_at,
        "revisited_at": case.revisited_at,
    }


@router.get("/cases", response_model=Page, operation_id="list_cases", responses=QUERY_RESPONSES)
def list_cases(
    session: SessionDep,
    _: Reader,
    limit: Limit = 50,
    offset: Offset = 0,
    status: Annotated[Literal["active", "quarantined"] | None, Query()] = None,
) -> dict:
    """The case library: features, chosen algorithm and hyperparameters, outcome, last update."""
    q = select(Case)
    if status is not None:
        q = q.where(Case.status == status)
    total = session.scalar(select(func.count()).select_from(q.subquery())) or 0
    rows = session.scalars(q.order_by(Case.updated_at.desc(), Case.id).limit(limit).offset(offset)).all()
    return {"items": [case_view(c) for c in rows], "total": total, "limit": limit, "offset": offset}


def _case(session: SessionDep, case_id: str) -> Case:
    case = by_id(session, Case, case_id)
    if case is None:
        raise not_found("case", case_id[:64])
    return case


@router.get("/cases/{case_id}", response_model=CaseOut, operation_id="get_case", responses=NOT_FOUND)
def get_case(case_id: str, session: SessionDep, _: Reader) -> dict:
    """One case: its features, chosen (a*, lambda*) and outcome (the library is shared by every key)."""
    return case_view(_case(session, case_id))


@router.get("/cases/{case_id}/results", operation_id="list_case_results", responses=NOT_FOUND)
def list_case_results(case_id: str, session: SessionDep, _: Reader) -> dict:
    """Every result that competed for the case, oldest first, with its outcome, the reason and its provenance."""
    rows = history(session, _case(session, case_id).id)
    return {"items": [
        {"id": r.id, "job_id": r.job_id, "algorithm": r.algorithm, "hyperparameters": r.hyperparameters,
         "score": r.score, "score_std": r.score_std, "restarts": r.restarts, "budget_env_steps": r.budget_env_steps,
         "metrics": r.metrics, "outcome": r.outcome, "reason": r.reason, "provenance": r.provenance,
         "created_at": r.created_at}
        for r in rows]}


@router.get("/cases/{case_id}/events", operation_id="list_case_events", responses=NOT_FOUND)
def list_case_events(case_id: str, session: SessionDep, _: Reader) -> dict:
    """The case's audit trail: who quarantined, restored or imported it, when and why."""
    rows = curation.events(session, _case(session, case_id).id)
    return {"items": [{"id": e.id, "action": e.action, "actor": e.actor, "reason": e.reason,
                       "created_at": e.created_at} for e in rows]}


def _curate(session: SessionDep, case_id: str, status: str, actor: str, reason: str) -> dict:
    case = _case(session, case_id)
    curation.set_status(session, case, status=status, actor=actor, reason=reason)
    session.commit()
    return case_view(case)


@router.post("/cases/{case_id}/quarantine", response_model=CaseOut, operation_id="quarantine_case",
             responses={**NOT_FOUND, **BODY_RESPONSES})
def quarantine_case(case_id: str, body: QuarantineIn, session: SessionDep, principal: Admin) -> dict:
    """Take a bad case out of selection and self-learning (admin); the reason joins its audit trail."""
    return _curate(session, case_id, "quarantined", principal.key_id or "local", body.reason)


@router.post("/cases/{case_id}/restore", response_model=CaseOut, operation_id="restore_case",
             responses={**NOT_FOUND, **BODY_RESPONSES})
def restore_case(case_id: str, body: QuarantineIn, session: SessionDep, principal: Admin) -> dict:
    """Put a quarantined case back into selection (admin); the reason joins its audit trail."""
    return _curate(session, case_id, "active", principal.key_id or "local", body.reason)


@router.post("/recommendations", response_model=Recommendation, operation_id="recommend", responses=BODY_RESPONSES)
def recommend(body: RecommendationIn, session: SessionDep, _: Submitter) -> Recommendation:
    """Steps 1 to 3 of the online process without running anything. Takes a job's body as it is:
    what does not bear on the choice (budget, restarts, seed, eval_episodes) is listed in `ignored`."""
    # Checked as a job's would be, so a body refused by POST /v1/jobs is refused here too.
    jobs.check_caps(body.budget.env_steps if body.budget else None, body.restarts)
    spec = specs.build(body)
    specs.store(session, spec)
    selection = select_configuration(session, spec, body.algorithm, body.hyperparameters)
    return Recommendation(**selection.model_dump(), ignored=body.ignored())


@router.get("/algorithms", operation_id="list_algorithms")
def list_algorithms(_: Reader) -> dict:
    """The algorithm registry (A, Lambda): each hyperparameter space and its defaults."""
    return {
        "items": [
            {"name": e.name, "title": e.title, "version": e.version, "description": e.description,
             "transfers_across_n": e.transfers_across_n, "defaults": e.defaults(), "space": e.space()}
            for e in registry.ALGORITHMS.values()
        ]
    }


@router.get("/presets", operation_id="list_presets")
def list_presets(_: Reader) -> dict:
    """The paper's scenarios, each on the 3 m map and the 6 m map of the robustness experiment."""
    return {"items": [{"name": name, **fields} for name, fields in PRESETS.items()]}
