"""Compute is a resource (OWASP API4 and API6): what one key may hold of the workers,
and what one run may ask of a worker's time limit.

Per API key, each a setting (0 turns it off): runs in flight (queued or running), agent-steps in
flight (env steps left to each such run's cap, times its team size: a step of 200 agents costs
forty of 5) and jobs a day. Past one, the submit is a 429 naming the quota and its value. The
open local user and the service's own jobs (self-learning, seeding) have no key and no quota:
the one has the machine to itself, the other is budgeted by its cycle (docs/decisions.md).

Checks hold a lock on the key's row (PostgreSQL), so two submits of one key racing past a quota
are serialised instead of both getting in.
"""

from __future__ import annotations

import math
from datetime import timedelta

from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.errors import InvalidField, QuotaExceeded
from app.library import budgets
from app.library.schemas import Selection
from app.models import ApiKey, Job, Run, RunStatus, Spec
from app.settings import get_settings
from sim.spec import ScenarioSpec

DAY = timedelta(hours=24)
IN_FLIGHT = (RunStatus.QUEUED, RunStatus.RUNNING)


def in_flight(session: Session, owner: str) -> tuple[int, int]:
    """(runs, agent-steps) the key has in flight: each queued or running run counts the env steps
    left to its cap, times its team size. Summed in SQL per scenario, so a key with hundreds of
    queued runs costs a row per scenario, not one per run, on every submit."""
    left = func.coalesce(Run.env_steps, 0)
    rows = session.execute(
        select(
            Spec.body,
            func.count(),
            func.sum(case((Job.budget_env_steps > left, Job.budget_env_steps - left), else_=0)),
        )
        .join(Run, Run.job_id == Job.id)
        .join(Spec, Spec.id == Job.spec_id)
        .where(Job.owner == owner, Run.status.in_(IN_FLIGHT))
        .group_by(Spec.id)
    ).all()
    runs = sum(count for _, count, _ in rows)
    return runs, sum(int(steps or 0) * int(body["n_agents"]) for body, _, steps in rows)


def check(session: Session, owner: str | None, *, restarts: int, cap: int, n_agents: int) -> None:
    """Refuse (QuotaExceeded, a 429) a job of `restarts` runs to `cap` env steps at `n_agents`
    that would take this key past one of its quotas."""
    settings = get_settings()
    counts_in_flight = bool(settings.quota_runs_in_flight or settings.quota_agent_steps)
    if owner is None or not (counts_in_flight or settings.quota_jobs_per_day):
        return
    # One submit of a key at a time past this point (no-op on SQLite, which has one writer).
    session.execute(select(ApiKey.id).where(ApiKey.id == owner).with_for_update())
    runs, agent_steps = in_flight(session, owner) if counts_in_flight else (0, 0)
    if settings.quota_runs_in_flight and runs + restarts > settings.quota_runs_in_flight:
        raise QuotaExceeded(
            "runs_in_flight",
            f"runs in flight: this key has {runs} queued or running and the job adds {restarts}, "
            f"over the quota of {settings.quota_runs_in_flight} (COGRL_QUOTA_RUNS_IN_FLIGHT); "
            "wait for some to finish, or cancel some",
        )
    asked = restarts * cap * n_agents
    if settings.quota_agent_steps and agent_steps + asked > settings.quota_agent_steps:
        raise QuotaExceeded(
            "agent_steps",
            f"agent-steps in flight: this key has {agent_steps:,} queued or running and the job "
            f"adds {asked:,} ({restarts} restart(s) x {cap:,} env steps x {n_agents} agents), over "
            f"the quota of {settings.quota_agent_steps:,} (COGRL_QUOTA_AGENT_STEPS)",
        )
    if settings.quota_jobs_per_day:
        count, oldest = session.execute(
            select(func.count(), func.min(Job.created_at)).where(
                Job.owner == owner, Job.created_at > utcnow() - DAY
            )
        ).one()
        if count + 1 > settings.quota_jobs_per_day:
            # The place frees when the oldest of the day's jobs turns a day old.
            wait = (oldest + DAY - utcnow()).total_seconds() if oldest is not None else 3600
            raise QuotaExceeded(
                "jobs_per_day",
                f"jobs a day: this key made {count} in the last 24 h, the quota is "
                f"{settings.quota_jobs_per_day} (COGRL_QUOTA_JOBS_PER_DAY)",
                retry_after=max(1, math.ceil(wait)),
            )


def check_wall_time(
    selection: Selection, spec: ScenarioSpec, eval_episodes: int, *, user_budget: bool
) -> None:
    """A restart that cannot finish within the worker's time limit is refused at submit (422)
    instead of failing hours later: its cap's agent-steps at the measured loop speed
    (app.library.budgets.wall_s, the figures the budget proposal uses)."""
    assert selection.budget is not None
    limit = get_settings().job_time_limit_s
    evals = eval_episodes * spec.max_steps
    cap = selection.budget.cap
    expected = budgets.wall_s(selection.algorithm, spec.n_agents, cap, evals)
    if expected <= limit:
        return
    fits = budgets.steps_within(selection.algorithm, spec.n_agents, limit, evals)
    loc = ("budget", "env_steps") if user_budget else ("task", "n_agents")
    raise InvalidField(
        loc,
        f"a restart of {cap:,} env steps of {selection.algorithm} at {spec.n_agents} agents takes "
        f"about {_duration(expected)} at the measured loop speed (docs/benchmarks.md, "
        f"COGRL_WORKER_SPEED), past the time limit of {limit:,} s (COGRL_JOB_TIME_LIMIT_S); "
        + (f"at most {fits:,} env steps fit" if fits > 0 else "no budget fits"),
    )


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"
