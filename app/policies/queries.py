"""Reads of the policy registry: the listing, its filters, and what a policy is to the case
library (its case, the aliases it holds). Nothing here changes a row.

A policy's case is the case its job filed a result into; a case's `champion` is its incumbent
policy, the best restart of the job that filed the case's best result (as app.library.warm_start
reads it for warm starts), while the case is active. Aliases are derived from those rows on every
read, never stored, so an incumbent that changes moves the alias with it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from sqlalchemy import Select, select
from sqlalchemy.orm import Session, selectinload

from app.models import Case, CaseResult, Job, PolicyRecord, PolicyTag
from app.pagination import Keyset, Listing, paginate
from app.policies.service import Lister, visible

# The aliases a policy may hold. One so far: a case's incumbent is that case's champion.
Alias = Literal["champion"]

POLICIES = Keyset(PolicyRecord.created_at, PolicyRecord.id, time_desc=True, id_desc=True)


def champions() -> Select[Any]:
    """(case id, policy id) of every active case's incumbent policy."""
    return (
        select(Case.id.label("case_id"), Job.result["policy_id"].as_string().label("policy_id"))
        .join(CaseResult, Case.best_result_id == CaseResult.id)
        .join(Job, CaseResult.job_id == Job.id)
        .where(Case.status == "active")
    )


@dataclass(frozen=True)
class PolicyFilter:
    """A listing's filters; None: any."""

    algorithm: str | None = None
    name: str | None = None
    tag: str | None = None
    case_id: str | None = None
    job_id: str | None = None
    alias: Alias | None = None

    def where(self) -> list[Any]:
        where: list[Any] = []
        if self.algorithm is not None:
            where.append(PolicyRecord.algorithm == self.algorithm)
        if self.name is not None:
            where.append(PolicyRecord.name == self.name)
        if self.tag is not None:
            tagged = select(PolicyTag.policy_id).where(PolicyTag.tag == self.tag)
            where.append(PolicyRecord.id.in_(tagged))
        if self.case_id is not None:
            filed = select(CaseResult.job_id).where(CaseResult.case_id == self.case_id)
            where.append(PolicyRecord.job_id.in_(filed))
        if self.job_id is not None:
            where.append(PolicyRecord.job_id == self.job_id)
        if self.alias == "champion":
            where.append(PolicyRecord.id.in_(select(champions().subquery().c.policy_id)))
        return where


def list_policies(
    session: Session,
    viewer: Lister,
    filters: PolicyFilter,
    limit: int,
    offset: int = 0,
    cursor: str | None = None,
) -> Listing[PolicyRecord]:
    """The policies this viewer may see (app.policies.service.visible) that pass the filters,
    newest first."""
    q = (
        select(PolicyRecord)
        .options(selectinload(PolicyRecord.tag_rows))
        .where(visible(viewer), *filters.where())
    )
    return paginate(session, q, POLICIES, limit, offset, cursor)


@dataclass
class Standing:
    """What a policy is to the library: the case its job filed into, and the aliases it holds."""

    case_id: str | None = None
    aliases: list[str] = field(default_factory=list)


def standings(session: Session, policies: list[PolicyRecord]) -> dict[str, Standing]:
    """Each policy's Standing, by policy id: two queries whatever the number of policies."""
    out = {p.id: Standing() for p in policies}
    if not policies:
        return out
    jobs = {p.job_id for p in policies}
    filed = select(CaseResult.job_id, CaseResult.case_id).where(CaseResult.job_id.in_(jobs))
    case_of_job = {job_id: case_id for job_id, case_id in session.execute(filed)}
    for p in policies:
        out[p.id].case_id = case_of_job.get(p.job_id)
    # A policy is a champion through its own job: only those jobs' cases are looked at.
    held = champions().where(Job.id.in_(jobs))
    for _, policy_id in session.execute(held):
        if policy_id in out:
            out[policy_id].aliases.append("champion")
    return out
