"""Reads that the API and the dashboard share: listings and their pagination, and the queries
behind the pages, so that no route or page builds SQL of its own.

Writes and state transitions stay in app.jobs and app.cognition; nothing here changes a row.
"""

from __future__ import annotations

from typing import Any, TypeVar

from sqlalchemy import Select, bindparam, func, select
from sqlalchemy.orm import Session, lazyload

from app.models import Artifact, Case, Cycle, CycleStatus, Job, PolicyRecord, Run, Spec

T = TypeVar("T")


# --- pagination --------------------------------------------------------------------------------


def paginate(session: Session, query: Select[T], limit: int, offset: int) -> tuple[list[T], int]:
    """One page of an ordered query and the number of rows over all pages: the API's limit and
    offset, and the dashboard's page numbers through `page_offset`."""
    total = session.scalar(select(func.count()).select_from(query.order_by(None).subquery())) or 0
    return list(session.scalars(query.limit(limit).offset(offset)).all()), total


def page_offset(page: int, per_page: int) -> int:
    """The offset of a dashboard page (numbered from 1)."""
    return (page - 1) * per_page


def page_count(total: int, per_page: int) -> int:
    """Pages a listing fills; an empty one still shows one page."""
    return max(1, -(-total // per_page))


# --- jobs and runs -----------------------------------------------------------------------------


def list_jobs(
    session: Session, limit: int, offset: int, owner: str | None = None, status: str | None = None
) -> tuple[list[Job], int]:
    """Jobs newest first; `owner` None lists everyone's (an admin)."""
    q = select(Job)
    if owner is not None:
        q = q.where(Job.owner == owner)
    if status is not None:
        q = q.where(Job.status == status)
    return paginate(session, q.order_by(Job.created_at.desc(), Job.id.desc()), limit, offset)


def restart_curves(session: Session, job_id: str) -> list[tuple[int, list[dict[str, Any]]]]:
    """(restart, learning curve) of each of a job's runs, in restart order."""
    rows = session.execute(
        select(Run.restart, Run.curve).where(Run.job_id == job_id).order_by(Run.restart)
    ).all()
    return [(restart, list(curve or [])) for restart, curve in rows]


def artifact_kinds(session: Session, run_id: str) -> set[str]:
    """The kinds of artifact a run stored (policy, picture, episode, attention, ...)."""
    return set(session.scalars(select(Artifact.kind).where(Artifact.run_id == run_id).distinct()))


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


def list_cases(
    session: Session, limit: int, offset: int, status: str | None = None
) -> tuple[list[Case], int]:
    """The API's listing: most recently updated first."""
    q = select(Case)
    if status is not None:
        q = q.where(Case.status == status)
    return paginate(session, q.order_by(Case.updated_at.desc(), Case.id), limit, offset)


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


# --- self-learning -----------------------------------------------------------------------------


def list_cycles(session: Session, limit: int, offset: int) -> tuple[list[Cycle], int]:
    """Self-learning cycles, newest first."""
    return paginate(
        session, select(Cycle).order_by(Cycle.created_at.desc(), Cycle.id), limit, offset
    )


def any_cycle_running(session: Session) -> bool:
    return (
        session.scalar(select(Cycle.id).where(Cycle.status == CycleStatus.RUNNING).limit(1))
        is not None
    )


def lineage(session: Session, job: Job | None, depth: int = 8) -> list[dict[str, Any]]:
    """The chain of policies a job's weights descend from (policy transfer), nearest first: each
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
