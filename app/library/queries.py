"""Reads of the case library that the API and the dashboard share: listings, filters and
sorts, a case's history and lineage. Nothing here changes a row."""

from __future__ import annotations

from typing import Any

from sqlalchemy import bindparam, func, select
from sqlalchemy.orm import Session, lazyload

from app.models import (
    Case,
    CaseResult,
    Job,
    PolicyRecord,
    Spec,
)
from app.pagination import Keyset, Listing, paginate

# --- the case library --------------------------------------------------------------------------

N_AGENTS = Spec.body["n_agents"].as_integer()
SUCCESS = Case.metrics[("success_rate", "mean")].as_float()
# Sort keys of JSON values: a case without one sorts last whichever the order.
JSON_SORTS = frozenset({"success", "steps", "reward", "n_agents"})


def case_sort_column(sort: str) -> Any:
    return {
        "improved": Case.improved_at,
        "updated": Case.updated_at,
        "created": Case.created_at,
        "n_agents": N_AGENTS,
        "score": Case.score_lower,
        "restarts": Case.restarts,
        "success": SUCCESS,
        "steps": Case.metrics[("mean_steps", "mean")].as_float(),
        "reward": Case.metrics[("mean_reward", "mean")].as_float(),
    }[sort]


def case_filters(
    kind: str | None,
    algorithm: str | None,
    origin: str | None,
    status: str | None,
    n_min: int | None,
    n_max: int | None,
) -> list[Any]:
    """WHERE clauses over cases joined with their specs."""
    where = []
    if kind:
        where.append(Spec.kind == kind)
    if algorithm:
        where.append(Case.algorithm == algorithm)
    if origin:
        where.append(Case.origin == origin)
    if status:
        where.append(Case.status == status)
    if n_min is not None:
        where.append(N_AGENTS >= n_min)
    if n_max is not None:
        where.append(N_AGENTS <= n_max)
    return where


CASES = Keyset(Case.updated_at, Case.id, time_desc=True, id_desc=False)
# A case's results, oldest first (as the API has always listed them) or newest first (its page).
RESULTS_OLDEST = Keyset(CaseResult.created_at, CaseResult.id, time_desc=False, id_desc=False)
RESULTS_NEWEST = Keyset(CaseResult.created_at, CaseResult.id, time_desc=True, id_desc=True)


def list_cases(
    session: Session,
    limit: int,
    offset: int,
    status: str | None = None,
    cursor: str | None = None,
) -> Listing[Case]:
    """The API's listing: most recently updated first."""
    q = select(Case)
    if status is not None:
        q = q.where(Case.status == status)
    return paginate(session, q, CASES, limit, offset, cursor)


def case_history(
    session: Session,
    case_id: str,
    limit: int,
    offset: int = 0,
    cursor: str | None = None,
    newest_first: bool = False,
) -> Listing[CaseResult]:
    """A page of the results that competed for a case (app.library.service.history reads all)."""
    q = select(CaseResult).where(CaseResult.case_id == case_id)
    keyset = RESULTS_NEWEST if newest_first else RESULTS_OLDEST
    return paginate(session, q, keyset, limit, offset, cursor)


def case_rows(
    session: Session, where: list[Any], sort: str, order: str, limit: int, offset: int
) -> list[Any]:
    """The dashboard's page of cases, in two steps: sort and cut the page over the sort key and id
    alone, then read the page's columns, so a large library is never read whole."""
    column = case_sort_column(sort)
    if sort in JSON_SORTS:
        ordered = column.asc().nulls_last() if order == "asc" else column.desc().nulls_last()
    else:  # plain columns, never null: an index can serve the order
        ordered = column.asc() if order == "asc" else column.desc()
    joined = select(Case.id).join(Spec, Spec.id == Case.spec_id).where(*where)
    ids = joined.order_by(ordered, Case.id).limit(limit).offset(offset).subquery()
    return list(
        session.execute(
            select(
                Case.id,
                Case.algorithm,
                Case.hyperparameters,
                Case.metrics,
                Case.restarts,
                Case.improved_at,
                Case.origin,
                Case.status,
                Case.score,
                Case.score_std,
                Spec.body,
            )
            .join(Spec, Spec.id == Case.spec_id)
            .join(ids, ids.c.id == Case.id)
            .order_by(ordered, Case.id)
        ).all()
    )


def outcome_groups(session: Session, where: list[Any]) -> list[Any]:
    """(algorithm, n_agents, mean success, count) over the filtered cases, in one pass."""
    return list(
        session.execute(
            select(Case.algorithm, N_AGENTS, func.avg(SUCCESS), func.count())
            .join(Spec, Spec.id == Case.spec_id)
            .where(*where)
            .group_by(Case.algorithm, N_AGENTS)
        ).all()
    )


def case_algorithms(session: Session) -> set[str]:
    """Every algorithm some case was solved with (one that left the registry included)."""
    return set(session.scalars(select(Case.algorithm).distinct()))


def algorithm_in_library(session: Session, algorithm: str) -> bool:
    return session.scalar(select(Case.id).where(Case.algorithm == algorithm).limit(1)) is not None


# Built once (every selection runs it): composing a statement costs about as much as running it.
_CASES_BY_ID = (
    select(Case).options(lazyload(Case.spec)).where(Case.id.in_(bindparam("ids", expanding=True)))
)


def cases_by_id(session: Session, ids: list[str]) -> dict[str, Case]:
    """The cases of these ids that exist, without their specs."""
    if not ids:  # an empty library's every selection: no round trip
        return {}
    return {c.id: c for c in session.scalars(_CASES_BY_ID, {"ids": ids})}


def spec_bodies(session: Session, case_ids: list[str]) -> dict[str, dict[str, Any]]:
    """Each case's scenario, by case id."""
    return dict(
        session.execute(
            select(Case.id, Spec.body)
            .join(Spec, Spec.id == Case.spec_id)
            .where(Case.id.in_(case_ids))
        ).all()
    )


def count_active_cases(session: Session) -> int:
    return (
        session.scalar(select(func.count()).select_from(Case).where(Case.status == "active")) or 0
    )


def lineage(session: Session, job: Job | None, depth: int = 8) -> list[dict[str, Any]]:
    """The chain of policies a job's weights descend from (warm starts), nearest first: each
    link the policy, the job that trained it, its scenario and the case of that scenario. Ends at
    a job trained from random weights, at a policy since deleted, or after `depth` links."""
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    while job is not None and len(out) < depth:
        wanted = (job.selection or {}).get("warm_start")
        if not wanted:
            break
        policy = (
            session.get(PolicyRecord, job.warm_start_policy_id)
            if job.warm_start_policy_id
            else None
        )
        parent = session.get(Job, policy.job_id) if policy is not None else None
        case = (
            session.scalar(select(Case).where(Case.spec_id == policy.spec_id))
            if policy is not None
            else None
        )
        out.append(
            {
                "policy_id": wanted["policy_id"],
                "why": wanted.get("why", ""),
                "source": wanted.get("source", ""),
                "exists": policy is not None,
                "job": parent,
                "case": case,
                "body": parent.spec.body if parent is not None else {},
            }
        )
        if parent is None or parent.id in seen:
            break
        seen.add(parent.id)
        job = parent
    return out
