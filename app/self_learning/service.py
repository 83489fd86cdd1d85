"""The offline self-learning process (the paper's Table 1, second row), one cycle at a time.

A cycle is two short steps around ordinary jobs, so no worker process ever waits on it:
1. start (`POST /v1/self-learning/runs`, or beat every COGRL_SELF_LEARNING_INTERVAL_S): take the
   lock, sample cases, propose candidates (app.library.proposals), insert one job of purpose
   'self_learning' per candidate, commit, then send their runs. Workers train them like any job,
   so candidates scale out like any restart. Each job's finalise files its result into its case
   by the library's rule (app.library.service: recall the case's history, keep the better by
   the score and its uncertainty, bump the library so that every matcher refreshes). Candidates
   train under the stop rule towards what they must beat (`candidate_target`), and TPE
   candidates are pruned on their curves (app.self_learning.pruning).
2. close (on the worker that finished a candidate's last run, and on beat as a safety net): once
   every candidate job is over, record what was tried and kept and why, and free the slot.

Only one cycle runs at a time whatever the number of beat or worker processes: the partial unique
index uq_cycles_running refuses a second running row on both databases, and on PostgreSQL the
start and close steps also hold a transaction-scoped advisory lock, so two starters never both do
the sampling and proposing work.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from datetime import timedelta
from typing import Any

from pydantic import ValidationError
from sqlalchemy import func, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db import rows_changed, utcnow
from app.errors import Conflict, InvalidField, from_pydantic
from app.jobs import service as jobs
from app.library import budgets
from app.library.budgets import DEFAULT_TARGET
from app.library.configuration import Configuration
from app.library.control import known_hyperparameters
from app.library.proposals import Proposal, propose, seed_for
from app.library.schemas import BudgetProposal, Selection, TargetOut
from app.library.service import result_score
from app.models import (
    TERMINAL,
    Case,
    CaseResult,
    Cycle,
    CycleCandidate,
    CycleStatus,
    Job,
    Run,
    new_id,
)
from app.self_learning.schemas import CandidateOut, CycleIn, CycleOut
from app.settings import get_settings
from learn import registry

# pg_try_advisory_xact_lock key of the cycle slot (any fixed bigint; "cogrl" in ASCII).
LOCK_KEY = 0x636F67726C
# Cases read per ordering (weakest, oldest) before priorities are computed in Python.
SAMPLE_POOL = 200


class CycleBusy(Conflict):
    """A cycle is running, or another process is starting or closing one (the beat task logs it
    and waits for its next tick; the API says 409 with what is under way)."""


@dataclass(frozen=True)
class Plan:
    budget_env_steps: int
    candidate_env_steps: int | None
    restarts: int
    cases: int
    candidates_per_case: int
    case_ids: list[str] | None
    fixed_hyperparameters: dict[str, Any]
    eval_episodes: int
    tpe_top: int | None = None


def make_plan(body: CycleIn | None = None) -> Plan:
    """The settings' plan with the request's overrides; InvalidField naming the field when one is out of bounds."""
    s, b = get_settings(), body or CycleIn()
    budgets.check_caps(b.candidate_env_steps, b.restarts, env_steps_loc=("candidate_env_steps",))
    fixed = dict(b.fixed_hyperparameters or {})
    for key in sorted(set(fixed) - known_hyperparameters()):
        raise InvalidField(
            ("fixed_hyperparameters", key),
            "no registered algorithm has this hyperparameter",
        )
    for entry in registry.ALGORITHMS.values():
        try:
            entry.params(**{k: v for k, v in fixed.items() if k in entry.params.model_fields})
        except ValidationError as exc:
            raise from_pydantic(exc, ("fixed_hyperparameters",)) from exc
    return Plan(
        budget_env_steps=b.budget.env_steps if b.budget else s.self_learning_budget_env_steps,
        candidate_env_steps=b.candidate_env_steps,
        restarts=b.restarts or s.self_learning_restarts,
        cases=b.cases or s.self_learning_cases,
        candidates_per_case=b.candidates_per_case or s.self_learning_candidates,
        case_ids=b.case_ids,
        fixed_hyperparameters=fixed,
        eval_episodes=b.eval_episodes or s.eval_episodes,
        tpe_top=b.tpe_top,
    )


def try_lock(session: Session) -> bool:
    """The cycle slot's advisory lock for this transaction (PostgreSQL). SQLite has one writer at a
    time, and uq_cycles_running refuses a second running cycle there too."""
    if session.get_bind().dialect.name != "postgresql":
        return True
    return bool(session.scalar(text("SELECT pg_try_advisory_xact_lock(:key)"), {"key": LOCK_KEY}))


def has_active_cases(session: Session) -> bool:
    return session.scalar(select(Case.id).where(Case.status == "active").limit(1)) is not None


def running_cycle(session: Session) -> Cycle | None:
    return session.scalar(select(Cycle).where(Cycle.status == CycleStatus.RUNNING))


def start_cycle(
    session: Session, *, plan: Plan, trigger: str, actor: str
) -> tuple[Cycle, list[str]]:
    """Sample, propose and insert the candidate jobs; returns the cycle and the run ids to send after commit."""
    if not try_lock(session):
        raise CycleBusy("another process is starting or closing a cycle right now")
    other = running_cycle(session)
    if other is not None:
        raise CycleBusy(
            f"cycle {other.id} is running since {other.created_at:%Y-%m-%d %H:%M:%S} UTC"
        )
    cycle = Cycle(
        id=new_id(),
        status=CycleStatus.RUNNING,
        trigger=trigger,
        actor=actor,
        plan=asdict(plan),
        budget_env_steps=plan.budget_env_steps,
        spent_env_steps=0,
        sampled=[],
        kept=[],
        summary={},
    )
    try:
        with session.begin_nested():
            session.add(cycle)
            session.flush()
    except IntegrityError as exc:
        raise CycleBusy("another cycle is running") from exc
    sampled = sample_cases(session, plan)
    cycle.sampled = [entry for _, entry in sampled]
    queue: list[tuple[Case, int, list[Proposal]]] = []
    for case, entry in sampled:
        env_steps = plan.candidate_env_steps or entry["budget_env_steps"]
        proposals = propose(
            session,
            case,
            count=plan.candidates_per_case,
            budget_env_steps=env_steps,
            fixed=plan.fixed_hyperparameters,
            seed=seed_for(cycle.id, case.id),
            tpe_top=plan.tpe_top,
        )
        queue.append((case, env_steps, proposals))
        case.revisited_at = utcnow()
    run_ids: list[str] = []
    planned = over_budget = 0
    # Round-robin over the cases, so a budget that runs out still spreads over them.
    for rank in range(plan.candidates_per_case):
        for case, env_steps, proposals in queue:
            if rank >= len(proposals):
                continue
            cost = env_steps * plan.restarts
            if planned + cost > plan.budget_env_steps:
                over_budget += 1
                continue
            job = _candidate_job(
                session, cycle, case, proposals[rank], len(cycle.candidates), env_steps, plan
            )
            run_ids += [r.id for r in job.runs]
            planned += cost
    cycle.summary = {
        "planned_env_steps": planned,
        "left_out_for_budget": over_budget,
        "candidates": len(cycle.candidates),
    }
    if not cycle.candidates:
        why = "no active case to sample" if not sampled else "no candidate fits the budget"
        close_cycle(session, cycle, note=why)
    session.flush()
    return cycle, run_ids


def _candidate_job(
    session: Session,
    cycle: Cycle,
    case: Case,
    p: Proposal,
    position: int,
    env_steps: int,
    plan: Plan,
) -> Job:
    proposal = {
        "cycle_id": cycle.id,
        "case_id": case.id,
        "source": p.source,
        "why": p.why,
        "position": position,
    }
    # The stop rule: a challenger stops early only once it matches what it must beat; its cap and
    # its schedules are the env steps it is given, as the incumbent's runs had them, so that the
    # candidates stay comparable with the case's past results.
    target = candidate_target(case)
    given = (
        "the cycle's candidate_env_steps" if plan.candidate_env_steps else "the incumbent's budget"
    )
    why = {
        "target": f"{target:g} %: the larger of the default {DEFAULT_TARGET:g} % and the "
        "incumbent's mean validation success",
        "budget": f"{env_steps:,} env steps ({given}): the cap and the schedules' budget",
    }
    selection = Selection(
        algorithm=p.algorithm,
        hyperparameters=p.hyperparameters,
        source="self_learning",
        reason=f"self-learning cycle {cycle.id} for case {case.id}: {p.why}",
        confidence=0.0,
        feature_version=case.feature_version,
        features=case.features,
        proposal=proposal,
        warm_start=p.warm_start,
        warm_start_mode="auto",
        warm_start_note=None if p.warm_start else "trained from random weights",
        target=TargetOut(success_rate=target, source="default"),
        budget=BudgetProposal(
            env_steps=env_steps,
            cap=env_steps,
            source="user" if plan.candidate_env_steps else "case",
            expected_env_steps=env_steps,
            margin=1.0,
            why=why["budget"],
        ),
        why=why,
    )
    job = jobs.insert_job(
        session,
        spec_row=case.spec,
        selection=selection,
        budget_env_steps=env_steps,
        restarts=plan.restarts,
        seed=seed_for(cycle.id, str(position)),
        eval_episodes=plan.eval_episodes,
        purpose="self_learning",
    )
    cycle.candidates.append(
        CycleCandidate(
            position=position,
            case_id=case.id,
            job_id=job.id,
            source=p.source,
            **Configuration.of(p).columns(),
            why=p.why,
        )
    )
    session.flush()
    return job


def candidate_target(case: Case) -> float:
    """A candidate's target (percent): the default target, or the incumbent's mean validation
    success when it is higher (at most 100)."""
    mean = ((case.metrics or {}).get("success_rate") or {}).get("mean")
    return min(100.0, max(DEFAULT_TARGET, float(mean or 0.0)))


def _before(session: Session, case: Case) -> dict[str, Any]:
    best = session.get(CaseResult, case.best_result_id) if case.best_result_id else None
    return {
        "algorithm": case.algorithm,
        "score": case.score,
        "score_lower": case.score_lower,
        "restarts": case.restarts,
        "best_result_id": case.best_result_id,
        "budget_env_steps": best.budget_env_steps if best else get_settings().max_env_steps // 100,
    }


def sample_cases(session: Session, plan: Plan) -> list[tuple[Case, dict[str, Any]]]:
    """Weak outcomes, few restarts and low confidence (a low lower bound), and old first."""
    now = utcnow()
    if plan.case_ids:
        rows = {c.id: c for c in session.scalars(select(Case).where(Case.id.in_(plan.case_ids)))}
        for i, cid in enumerate(plan.case_ids):
            if cid not in rows:
                raise InvalidField(("case_ids", i), f"case {cid} not found")
            if rows[cid].status != "active":
                raise InvalidField(("case_ids", i), f"case {cid} is quarantined; restore it first")
        chosen = [(rows[cid], 0.0, "named in the request") for cid in dict.fromkeys(plan.case_ids)]
    else:
        active = select(Case).where(Case.status == "active")
        pool = {
            c.id: c
            for c in session.scalars(active.order_by(Case.score_lower, Case.id).limit(SAMPLE_POOL))
        }
        seen = func.coalesce(Case.revisited_at, Case.created_at)
        pool |= {
            c.id: c for c in session.scalars(active.order_by(seen, Case.id).limit(SAMPLE_POOL))
        }
        stale = get_settings().self_learning_stale_s
        ranked = []
        for c in pool.values():
            age = (now - (c.revisited_at or c.created_at)).total_seconds()
            need, due = 1.0 - c.score_lower, min(1.0, age / stale)
            last = (
                "never revisited"
                if c.revisited_at is None
                else f"last revisited {age / 3600:.1f} h ago"
            )
            ranked.append(
                (
                    c,
                    need + due,
                    f"lower bound {c.score_lower:.3f} over {c.restarts} restart(s), {last}",
                )
            )
        chosen = sorted(ranked, key=lambda t: (-t[1], t[0].id))[: plan.cases]
    return [
        (c, {"case_id": c.id, "priority": round(p, 4), "why": why, **_before(session, c)})
        for c, p, why in chosen
    ]


def advance(session: Session, cycle_id: str | None = None) -> list[str]:
    """Close every running cycle whose candidate jobs are all over (or that ran past its timeout)."""
    q = select(Cycle).where(Cycle.status == CycleStatus.RUNNING)
    if cycle_id is not None:
        q = q.where(Cycle.id == cycle_id)
    closed = []
    timeout = timedelta(seconds=get_settings().self_learning_timeout_s)
    for cycle in session.scalars(q).all():
        ids = [c.job_id for c in cycle.candidates if c.job_id]
        open_jobs = session.scalars(
            select(Job).where(Job.id.in_(ids), Job.status.not_in(TERMINAL))
        ).all()
        note = None
        if open_jobs:
            if utcnow() - cycle.created_at < timeout:
                continue
            for job in open_jobs:
                jobs.cancel_job(session, job)
            note = f"timed out after {timeout}; {len(open_jobs)} candidate job(s) cancelled"
        if not try_lock(session):
            continue
        if close_cycle(
            session, cycle, note=note, status=CycleStatus.FAILED if note else CycleStatus.SUCCEEDED
        ):
            closed.append(cycle.id)
    return closed


def close_cycle(
    session: Session,
    cycle: Cycle,
    *,
    note: str | None = None,
    status: CycleStatus = CycleStatus.SUCCEEDED,
) -> bool:
    """Record what was tried and kept and why; one effect however many processes try."""
    ids = [c.job_id for c in cycle.candidates if c.job_id]
    results = {
        r.job_id: r for r in session.scalars(select(CaseResult).where(CaseResult.job_id.in_(ids)))
    }
    statuses = dict(session.execute(select(Job.id, Job.status).where(Job.id.in_(ids))).all())
    # What the runs trained: a finished run's env_steps are its outcome's (a run the stop rule
    # ended early counts the steps it took, not its cap), an unfinished one's its last progress.
    spent = (
        session.scalar(select(func.coalesce(func.sum(Run.env_steps), 0)).where(Run.job_id.in_(ids)))
        or 0
    )
    kept = []
    for entry in cycle.sampled:
        case = session.get(Case, entry["case_id"])
        if case is None:
            continue
        mine = [
            results[c.job_id]
            for c in cycle.candidates
            if c.case_id == case.id and c.job_id in results
        ]
        changed = case.best_result_id != entry["best_result_id"]
        winner = next((r for r in mine if r.id == case.best_result_id), None) if changed else None
        if winner is not None:
            why = f"{winner.algorithm} from result {winner.id} replaced the incumbent: {winner.reason}"
        elif mine:
            best = max(mine, key=lambda r: result_score(r).lower)
            why = (
                f"the incumbent held against {len(mine)} candidate(s); the strongest: {best.reason}"
            )
        else:
            why = "no candidate finished"
        kept.append(
            {
                "case_id": case.id,
                "changed": changed,
                "why": why,
                "before": {k: entry[k] for k in ("algorithm", "score", "score_lower", "restarts")},
                "after": {
                    "algorithm": case.algorithm,
                    "score": case.score,
                    "score_lower": case.score_lower,
                    "restarts": case.restarts,
                },
            }
        )
    outcomes = Counter(r.outcome for r in results.values())
    summary = {
        **cycle.summary,
        "filed": len(results),
        "jobs": dict(Counter(statuses.values())),
        "outcomes": dict(outcomes),
        "cases_changed": sum(k["changed"] for k in kept),
        "mean_score_before": _mean([k["before"]["score"] for k in kept]),
        "mean_score_after": _mean([k["after"]["score"] for k in kept]),
        **({"note": note} if note else {}),
    }
    done = rows_changed(
        session.execute(
            update(Cycle)
            .where(Cycle.id == cycle.id, Cycle.status == CycleStatus.RUNNING)
            .values(
                status=status,
                kept=kept,
                summary=summary,
                spent_env_steps=int(spent),
                finished_at=utcnow(),
                error=note if status != CycleStatus.SUCCEEDED else None,
            )
            .execution_options(synchronize_session=False)
        )
    )
    session.refresh(cycle)
    return bool(done)


def cancel_cycle(session: Session, cycle: Cycle, actor: str) -> None:
    """Cancel the candidate jobs still open and close the cycle with what had finished."""
    for cand in cycle.candidates:
        job = session.get(Job, cand.job_id) if cand.job_id else None
        if job is not None and job.status not in TERMINAL:
            jobs.cancel_job(session, job)
    close_cycle(session, cycle, note=f"cancelled by {actor}", status=CycleStatus.CANCELLED)


def cycle_view(session: Session, cycle: Cycle) -> CycleOut:
    """The cycle's record: what it sampled, tried (each candidate's job and outcome), kept and why."""
    ids = [c.job_id for c in cycle.candidates if c.job_id]
    statuses = dict(session.execute(select(Job.id, Job.status).where(Job.id.in_(ids))).all())
    results = {
        r.job_id: r for r in session.scalars(select(CaseResult).where(CaseResult.job_id.in_(ids)))
    }
    tried = []
    for c in cycle.candidates:
        r = results.get(c.job_id)
        tried.append(
            CandidateOut(
                position=c.position,
                case_id=c.case_id,
                source=c.source,
                why=c.why,
                algorithm=c.algorithm,
                hyperparameters=c.hyperparameters,
                job_id=c.job_id,
                job_status=statuses.get(c.job_id) if c.job_id is not None else None,
                outcome=r.outcome if r else None,
                reason=r.reason if r else None,
                score={"mean": r.score, "std": r.score_std, "restarts": r.restarts} if r else None,
            )
        )
    return CycleOut(
        id=cycle.id,
        status=cycle.status,
        trigger=cycle.trigger,
        actor=cycle.actor,
        plan=cycle.plan,
        budget={"env_steps": cycle.budget_env_steps},
        spent_env_steps=cycle.spent_env_steps,
        sampled=cycle.sampled,
        tried=tried,
        kept=cycle.kept,
        summary=cycle.summary,
        error=cycle.error,
        created_at=cycle.created_at,
        finished_at=cycle.finished_at,
    )


def after_run(session: Session, run_id: str) -> list[str]:
    """On the worker, once a run is over: close its cycle if it was a candidate's last run."""
    row = session.execute(
        select(Job.id, Job.purpose, Job.status)
        .join(Run, Run.job_id == Job.id)
        .where(Run.id == run_id)
    ).first()
    if row is None or row.purpose != "self_learning" or row.status not in TERMINAL:
        return []
    cycle_id = session.scalar(
        select(CycleCandidate.cycle_id).where(CycleCandidate.job_id == row.id)
    )
    return advance(session, cycle_id) if cycle_id else []


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None
