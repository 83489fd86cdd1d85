"""The memory module: the case library (read, and curated by admins), the algorithm registry, the presets."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query

from app import queue, timing
from app.auth.service import Admin, Reader, Submitter
from app.db import by_id
from app.deps import Cursor, Limit, Offset, SessionDep
from app.errors import NotFound
from app.http_errors import AUTH_RESPONSES, BODY_RESPONSES, NOT_FOUND, QUERY_RESPONSES, Problem
from app.library import budgets, curation, importance
from app.library import queries as library_queries
from app.library.control import select_for
from app.library.schemas import (
    AlgorithmOut,
    CaseEventOut,
    CaseOut,
    CaseResultOut,
    ImportanceOut,
    QuarantineIn,
    Recommendation,
    RecommendationIn,
    ask_of,
)
from app.models import Case
from app.pagination import Items, Page
from app.routing import JsonRoute
from app.scenarios import service as specs
from app.scenarios.schemas import PresetOut
from learn import registry
from sim.spec import PRESETS

router = APIRouter(prefix="/v1", tags=["library"], responses=AUTH_RESPONSES, route_class=JsonRoute)

ALREADY: dict[int | str, dict[str, Any]] = {
    409: {"model": Problem, "description": "the case already has that status"}
}


@router.get(
    "/cases", response_model=Page[CaseOut], operation_id="list_cases", responses=QUERY_RESPONSES
)
def list_cases(
    session: SessionDep,
    _: Reader,
    limit: Limit = 50,
    offset: Offset = 0,
    cursor: Cursor = None,
    status: Annotated[Literal["active", "quarantined"] | None, Query()] = None,
) -> Page[CaseOut]:
    """The case library: features, chosen algorithm and hyperparameters, outcome, last update."""
    page = library_queries.list_cases(session, limit, offset, status, cursor)
    return Page[CaseOut].of(page, [CaseOut.model_validate(c) for c in page.items], limit, offset)


def _case(session: SessionDep, case_id: str) -> Case:
    case = by_id(session, Case, case_id)
    if case is None:
        raise NotFound("case", case_id[:64])
    return case


@router.get(
    "/cases/{case_id}", response_model=CaseOut, operation_id="get_case", responses=NOT_FOUND
)
def get_case(case_id: str, session: SessionDep, _: Reader) -> CaseOut:
    """One case: its features, chosen (a*, lambda*) and outcome (the library is shared by every key)."""
    return CaseOut.model_validate(_case(session, case_id))


@router.get(
    "/cases/{case_id}/results",
    response_model=Page[CaseResultOut],
    operation_id="list_case_results",
    responses={**NOT_FOUND, **QUERY_RESPONSES},
)
def list_case_results(
    case_id: str,
    session: SessionDep,
    _: Reader,
    limit: Limit = 100,
    offset: Offset = 0,
    cursor: Cursor = None,
    order: Annotated[
        Literal["oldest", "newest"], Query(description="oldest first or newest first")
    ] = "oldest",
) -> Page[CaseResultOut]:
    """The results that competed for the case, a page at a time, with each one's outcome, the
    reason and its provenance."""
    case = _case(session, case_id)
    page = library_queries.case_history(session, case.id, limit, offset, cursor, order == "newest")
    items = [CaseResultOut.model_validate(r) for r in page.items]
    return Page[CaseResultOut].of(page, items, limit, offset)


@router.get(
    "/cases/{case_id}/events",
    response_model=Items[CaseEventOut],
    operation_id="list_case_events",
    responses=NOT_FOUND,
)
def list_case_events(case_id: str, session: SessionDep, _: Reader) -> Items[CaseEventOut]:
    """The case's audit trail: who quarantined, restored or imported it, when and why."""
    rows = curation.events(session, _case(session, case_id).id)
    return Items[CaseEventOut](items=[CaseEventOut.model_validate(e) for e in rows])


def _curate(session: SessionDep, case_id: str, status: str, actor: str, reason: str) -> CaseOut:
    case = _case(session, case_id)
    curation.set_status(session, case, status=status, actor=actor, reason=reason)
    session.commit()
    return CaseOut.model_validate(case)


@router.post(
    "/cases/{case_id}/quarantine",
    response_model=CaseOut,
    operation_id="quarantine_case",
    responses={**NOT_FOUND, **BODY_RESPONSES, **ALREADY},
)
def quarantine_case(
    case_id: str, body: QuarantineIn, session: SessionDep, principal: Admin
) -> CaseOut:
    """Take a bad case out of selection and self-learning (admin); the reason joins its audit trail."""
    return _curate(session, case_id, "quarantined", principal.key_id or "local", body.reason)


@router.post(
    "/cases/{case_id}/restore",
    response_model=CaseOut,
    operation_id="restore_case",
    responses={**NOT_FOUND, **BODY_RESPONSES, **ALREADY},
)
def restore_case(
    case_id: str, body: QuarantineIn, session: SessionDep, principal: Admin
) -> CaseOut:
    """Put a quarantined case back into selection (admin); the reason joins its audit trail."""
    return _curate(session, case_id, "active", principal.key_id or "local", body.reason)


@router.post(
    "/recommendations",
    response_model=Recommendation,
    operation_id="recommend",
    responses=BODY_RESPONSES,
)
def recommend(body: RecommendationIn, session: SessionDep, principal: Submitter) -> Recommendation:
    """Steps 1 to 3 of the online process without running anything. Takes a job's body as it is:
    what does not bear on the choice (budget, restarts, seed, eval_episodes, device) is listed in
    `ignored`."""
    # Checked as a job's would be, so a body refused by POST /v1/jobs is refused here too.
    ask = ask_of(body)
    budgets.check_caps(ask.cap_env_steps, body.restarts)
    queue.run_device(body.device)
    spec = specs.build(body)
    with timing.phase("spec"):
        specs.store(session, spec)
    selection = select_for(session, spec, ask, principal.owns)
    return Recommendation(**selection.model_dump(), ignored=body.ignored())


@router.get("/algorithms", response_model=Items[AlgorithmOut], operation_id="list_algorithms")
def list_algorithms(_: Reader) -> dict:
    """The algorithm registry (A, Lambda): each hyperparameter space and its defaults."""
    return {
        "items": [
            {
                "name": e.name,
                "title": e.title,
                "version": e.version,
                "description": e.description,
                "transfers_across_n": e.capabilities.team_size_free,
                "defaults": e.defaults(),
                "space": e.space(),
            }
            for e in registry.ALGORITHMS.values()
        ]
    }


@router.get(
    "/algorithms/{name}/importance",
    response_model=ImportanceOut,
    operation_id="get_algorithm_importance",
    responses=NOT_FOUND,
)
def get_importance(name: str, session: SessionDep, _: Reader) -> dict:
    """Which of the algorithm's hyperparameters mattered, by PED-ANOVA over every result of it in
    the library (each score relative to its case's mean); None with the reason while the history
    is too small."""
    if name not in registry.ALGORITHMS:
        raise NotFound("algorithm", name[:64])
    return {"algorithm": name, **importance.importances(session, name)}


@router.get("/presets", response_model=Items[PresetOut], operation_id="list_presets")
def list_presets(_: Reader) -> dict:
    """The paper's scenarios, each on the 3 m map and the 6 m map of the robustness experiment."""
    return {"items": [{"name": name, **fields} for name, fields in PRESETS.items()]}
