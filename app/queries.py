"""Reads that the API and the dashboard share: listings and their pagination, and the queries
behind the pages, so that no route or page builds SQL of its own.

Writes and state transitions stay in app.jobs and app.cognition; nothing here changes a row.
"""

from __future__ import annotations

import base64
import json
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Generic, TypeVar

from sqlalchemy import Select, and_, bindparam, func, or_, select
from sqlalchemy.orm import InstrumentedAttribute, Session, lazyload

from app.errors import InvalidField
from app.models import (
    Artifact,
    Case,
    CaseResult,
    Cycle,
    CycleStatus,
    Job,
    PolicyRecord,
    Run,
    Spec,
)

T = TypeVar("T")


# --- pagination --------------------------------------------------------------------------------

# OFFSET reads and drops every row it skips, so a deep offset costs a scan of the table; a listing
# skips at most this many rows by offset, and further pages go by cursor, which seeks instead.
MAX_OFFSET = 10_000
# A listing's `total` is counted up to this many rows, so the count never reads a whole table.
MAX_TOTAL = 10_000
_ID = re.compile(r"[0-9a-f]{1,64}")


@dataclass(frozen=True)
class Keyset:
    """A listing's order, a timestamp then the id (each ascending or descending): the page after a
    row starts where that row's key is, found through the index instead of by skipping rows."""

    time: InstrumentedAttribute[datetime]
    id: InstrumentedAttribute[str]
    time_desc: bool = True
    id_desc: bool = False

    def order(self) -> list[Any]:
        return [
            self.time.desc() if self.time_desc else self.time.asc(),
            self.id.desc() if self.id_desc else self.id.asc(),
        ]

    def cursor_of(self, row: Any) -> str:
        key = [getattr(row, self.time.key).isoformat(), getattr(row, self.id.key)]
        return base64.urlsafe_b64encode(json.dumps(key).encode()).decode().rstrip("=")

    def after(self, cursor: str) -> Any:
        """Rows after the cursor's row in this order; Invalid naming `cursor` for one we never gave."""
        try:
            raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
            stamp, key = json.loads(raw)
            when = datetime.fromisoformat(stamp)
            # Ids are hex (models.new_id); anything else (a NUL byte, say) never reaches SQL.
            if not isinstance(key, str) or not _ID.fullmatch(key) or when.tzinfo is None:
                raise ValueError(key)
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            raise InvalidField(
                ("query", "cursor"), "not a cursor: pass a page's `next` as it came"
            ) from exc
        time_beyond = self.time < when if self.time_desc else self.time > when
        id_beyond = self.id < key if self.id_desc else self.id > key
        # The first term is a plain range, so the index on the timestamp serves the seek.
        edge = self.time <= when if self.time_desc else self.time >= when
        return and_(edge, or_(time_beyond, and_(self.time == when, id_beyond)))


@dataclass(frozen=True)
class Listing(Generic[T]):
    """One page of a listing: its rows, the rows over all pages (counted up to MAX_TOTAL) and the
    cursor of the next page (None on the last)."""

    items: list[T]
    total: int
    total_exact: bool
    next: str | None


def count_upto(session: Session, query: Select[Any], cap: int = MAX_TOTAL) -> tuple[int, bool]:
    """The rows of a query up to `cap`, and whether that is all of them: the count stops reading
    at cap + 1 rows."""
    capped = query.order_by(None).limit(cap + 1).subquery()
    n = session.scalar(select(func.count()).select_from(capped)) or 0
    return min(n, cap), n <= cap


def paginate(
    session: Session,
    query: Select[Any],
    keyset: Keyset,
    limit: int,
    offset: int = 0,
    cursor: str | None = None,
) -> Listing[Any]:
    """One page of a query in `keyset`'s order: after `cursor` when given, then `offset` rows
    skipped; the API's limit, offset and cursor, and the dashboard's page numbers (page_offset)."""
    if offset > MAX_OFFSET:
        raise InvalidField(("query", "offset"), f"at most {MAX_OFFSET}: page further with `cursor`")
    total, exact = count_upto(session, query)
    if cursor is not None:
        query = query.where(keyset.after(cursor))
    rows = list(
        session.scalars(query.order_by(*keyset.order()).limit(limit + 1).offset(offset)).all()
    )
    more = len(rows) > limit
    rows = rows[:limit]
    return Listing(rows, total, exact, keyset.cursor_of(rows[-1]) if more else None)


def page_offset(page: int, per_page: int, name: str = "page") -> int:
    """The offset of a dashboard page (numbered from 1); Invalid naming the page's query
    parameter (`name`) past MAX_OFFSET."""
    offset = (page - 1) * per_page
    if offset > MAX_OFFSET:
        raise InvalidField(
            ("query", name),
            f"page {page} at {per_page} per page skips {offset:,} rows; at most {MAX_OFFSET:,} "
            "(filter the list, or page through the API's cursor)",
        )
    return offset


def page_count(total: int, per_page: int) -> int:
    """Pages a listing fills that page numbers reach; an empty one still shows one page."""
    return max(1, min(-(-total // per_page), MAX_OFFSET // per_page + 1))


# --- jobs and runs -----------------------------------------------------------------------------


JOBS = Keyset(Job.created_at, Job.id, time_desc=True, id_desc=True)


def list_jobs(
    session: Session,
    limit: int,
    offset: int,
    owner: str | None = None,
    status: str | None = None,
    cursor: str | None = None,
) -> Listing[Job]:
    """Jobs newest first; `owner` None lists everyone's (an admin)."""
    q = select(Job)
    if owner is not None:
        q = q.where(Job.owner == owner)
    if status is not None:
        q = q.where(Job.status == status)
    return paginate(session, q, JOBS, limit, offset, cursor)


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
    """A page of the results that competed for a case (app.cognition.library.history reads all)."""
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


CYCLES = Keyset(Cycle.created_at, Cycle.id, time_desc=True, id_desc=False)


def list_cycles(
    session: Session, limit: int, offset: int, cursor: str | None = None
) -> Listing[Cycle]:
    """Self-learning cycles, newest first."""
    return paginate(session, select(Cycle), CYCLES, limit, offset, cursor)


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
