"""Jobs and their runs: the state machine the database owns.

Every transition is a conditional UPDATE (`... WHERE status = 'queued'`), so a message delivered
twice, or two workers racing for one run, has one effect. The API creates and cancels; workers
claim runs, report progress and finish them; the last run to finish finalises the job.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, cast

from sqlalchemy import ColumnDefault, Table, insert, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, joinedload, make_transient_to_detached

from app import queue
from app.db import by_id, db_now, utcnow
from app.errors import NotFound
from app.jobs import quotas
from app.jobs import service as jobs
from app.jobs.runs import finalize_job
from app.library.budgets import check_caps
from app.library.configuration import Ask, Configuration
from app.library.control import default_portfolio, select_for
from app.library.features import FEATURE_VERSION, extract
from app.library.schemas import Selection
from app.models import (
    TERMINAL,
    Job,
    JobStatus,
    Run,
    RunStatus,
    Spec,
)
from app.policies.service import Viewer
from app.scenarios import service as specs
from app.settings import RunDevice, get_settings
from learn import registry
from sim.evaluation import TRAIN_SEED_LIMIT
from sim.spec import ScenarioSpec, preset


def run_seed(job_seed: int, restart: int) -> int:
    """Training seed of a restart: spread out, reproducible, always below the validation range."""
    digest = hashlib.sha256(f"cogrl:{job_seed}:{restart}".encode()).digest()
    return int.from_bytes(digest[:8], "big") % TRAIN_SEED_LIMIT


@dataclass(frozen=True)
class Submission:
    """A job as the service takes it: the scenario (perceived), what its user asks of the choice,
    and how its restarts run. `eval_episodes` None: the service's setting. `device`: the queue
    its runs go to, "cpu" or "gpu" (None: COGRL_ROUTE_RUNS)."""

    spec: ScenarioSpec
    ask: Ask = field(default_factory=Ask)
    restarts: int = 1
    seed: int = 0
    eval_episodes: int | None = None
    device: RunDevice | None = None


def create_job(
    session: Session,
    submission: Submission,
    owner: str | None = None,
    purpose: str = "online",
    viewer: Viewer | None = None,
    stamped: bool = False,
) -> Job:
    """Steps 1 to 3 of the online process (perceive, extract, select), then the job's rows.
    `viewer`: who asks, for the policies they may name as a warm start (None: the service).
    `stamped`: the caller sends the runs as soon as they are committed (send_new_runs)."""
    settings = get_settings()
    spec, ask = submission.spec, submission.ask
    check_caps(ask.cap_env_steps, submission.restarts)
    device = queue.run_device(submission.device)
    row = specs.store(session, spec)
    selection = select_for(session, spec, ask, viewer.owns if viewer is not None else None)
    assert selection.budget is not None  # select_for always proposes one
    eval_episodes = submission.eval_episodes or settings.eval_episodes
    quotas.check_wall_time(
        selection, spec, eval_episodes, user_budget=ask.cap_env_steps is not None
    )
    quotas.check(
        session,
        owner,
        restarts=submission.restarts,
        cap=selection.budget.cap,
        n_agents=spec.n_agents,
    )
    return insert_job(
        session,
        spec_row=row,
        selection=selection,
        budget_env_steps=selection.budget.cap,
        restarts=submission.restarts,
        seed=submission.seed,
        eval_episodes=eval_episodes,
        purpose=purpose,
        owner=owner,
        device=device,
        stamped=stamped,
    )


def insert_job(
    session: Session,
    *,
    spec_row: Spec,
    selection: Selection,
    budget_env_steps: int,
    restarts: int,
    seed: int,
    eval_episodes: int,
    purpose: str,
    owner: str | None = None,
    device: RunDevice | None = None,
    stamped: bool = False,
) -> Job:
    """The job's row and one queued run per restart (also used by self-learning cycles and seeding).
    `budget_env_steps` is the cap; the selection's budget and target, when it has them, give
    the schedules' env steps and the stop rule. `device` None: COGRL_ROUTE_RUNS.

    `stamped`: the runs' `dispatched_at` is written in their INSERT, for a caller that sends them
    right after the commit (send_new_runs), which unstamps any the broker refuses. The submit
    route's outbox is then one commit, not two (docs/decisions.md, "A submit commits once")."""
    proposal, target = selection.budget, selection.target
    leave = ("dispatched_at",) if stamped else ()
    job_row = _row(
        _JOBS,
        spec_id=spec_row.id,
        status=JobStatus.QUEUED,
        purpose=purpose,
        **Configuration.of(selection).columns(),
        selection=selection.model_dump(mode="json"),
        budget_env_steps=budget_env_steps,
        schedule_env_steps=min(proposal.env_steps, budget_env_steps) if proposal else None,
        target=target.model_dump(exclude={"source"}) if target is not None else None,
        restarts=restarts,
        seed=seed,
        eval_episodes=eval_episodes,
        device=device or get_settings().route_runs,
        owner=owner,
        warm_start_policy_id=selection.warm_start.policy_id if selection.warm_start else None,
    )
    # Stamped, the INSERT writes `dispatched_at` by the database's clock: it is left out of the
    # rows, and so out of the objects, which read it when asked.
    run_rows = [
        _row(_RUNS, job_id=job_row["id"], restart=r, seed=run_seed(seed, r), leave=leave)
        for r in range(restarts)
    ]
    # Two prepared INSERTs rather than the unit of work's flush, which cost a third of a submit
    # in process for two rows (docs/decisions.md, "A submit commits once"); the objects are then
    # made from the same values, as if loaded, so nothing is read back.
    session.flush()  # whatever the caller added first goes in first, as a flush would order it
    session.execute(_INSERT_JOB, job_row)
    session.execute(_INSERT_STAMPED_RUN if stamped else _INSERT_RUN, run_rows)
    job = Job(**job_row)
    job.spec = spec_row
    job.runs = [Run(**r) for r in run_rows]
    for row in (job, *job.runs):
        make_transient_to_detached(row)  # a column left out is expired: read on use
    session.add(job)
    return job


_JOBS = cast(Table, Job.__table__)
_RUNS = cast(Table, Run.__table__)
_INSERT_JOB = insert(_JOBS)
_INSERT_RUN = insert(_RUNS)
_INSERT_STAMPED_RUN = insert(_RUNS).values(dispatched_at=db_now())


def _row(table: Table, *, leave: tuple[str, ...] = (), **given: Any) -> dict[str, Any]:
    """Every column of a new row of `table`: the value given, else the column's Python default,
    else None, so the object made from it has those attributes loaded. Left out, for the
    database to fill and the object to read when asked: the columns in `leave`, and those with
    a server default or a SQL expression as their only default."""
    out = dict(given)
    for column in table.columns:
        default = column.default
        if column.key in out or column.key in leave:
            continue
        if isinstance(default, ColumnDefault) and default.is_callable:
            out[column.key] = default.arg(None)
        elif isinstance(default, ColumnDefault) and default.is_scalar:
            out[column.key] = default.arg
        elif default is None and column.server_default is None:
            out[column.key] = None
    return out


def mark_dispatched(session: Session, run_ids: list[str]) -> None:
    # The database's clock, as lost_runs judges it by.
    session.execute(update(Run).where(Run.id.in_(run_ids)).values(dispatched_at=db_now()))


def send_runs(session: Session, run_ids: list[str]) -> int:
    """Send committed runs to the broker, each to its job's queue (the job queue, or the gpu
    queue for a job on device gpu), and note when. A run the broker refuses keeps
    `dispatched_at` NULL: it stays queued in the database and the reaper sends it later."""
    if not run_ids:
        return 0
    settings = get_settings()
    devices = dict(
        session.execute(select(Run.id, Job.device).join(Job).where(Run.id.in_(run_ids))).all()
    )
    sent = [
        run_id
        for run_id in run_ids
        if queue.dispatch(run_id, settings.run_queue(devices.get(run_id, "cpu")))
    ]
    if sent:
        try:
            mark_dispatched(session, sent)
            session.commit()
        except SQLAlchemyError:
            # The job is committed and its messages went out: the answer stays 202. The reaper may
            # send a run once more (dispatched_at is still NULL); claim_run absorbs the repeat.
            session.rollback()
    return len(sent)


def send_new_runs(session: Session, job: Job) -> int:
    """Send the runs of a job committed with their sending stamped (insert_job's `stamped`) to
    the job's queue. A run the broker refuses is unstamped, so the reaper sends it within
    seconds (undispatched_runs); if even that commit fails, the stamp ages and the reaper finds
    the run lost (lost_runs), after COGRL_REDISPATCH_AFTER_S."""
    to = get_settings().run_queue(job.device)
    refused = [run.id for run in job.runs if not queue.dispatch(run.id, to)]
    if refused:
        try:
            session.execute(
                update(Run)
                .where(Run.id.in_(refused), Run.status == RunStatus.QUEUED)
                .values(dispatched_at=None)
            )
            session.commit()
        except SQLAlchemyError:
            session.rollback()
    return len(job.runs) - len(refused)


def find_job_for(session: Session, viewer: Viewer, job_id: str, fresh: bool = False) -> Job | None:
    """The job if this viewer may see it; None both when it does not exist and when it is another
    user's, so that no caller can tell the two apart. `fresh`: as the database has it now, its
    runs too, even where the session already holds them."""
    # The runs in the job's own statement: one round trip, and about half the time of the
    # relationship's second (selectin) statement for the one job (docs/benchmarks.md).
    job = by_id(session, Job, job_id, fresh, options=[joinedload(Job.runs)])
    return job if job is not None and viewer.owns(job.owner) else None


def get_job_for(session: Session, viewer: Viewer, job_id: str, fresh: bool = False) -> Job:
    """As find_job_for, for the API and the job pages: a missing (or hidden) job is NotFound."""
    job = find_job_for(session, viewer, job_id, fresh)
    if job is None:
        raise NotFound("job", job_id[:64])
    return job


def cancel_job(session: Session, job: Job) -> Job:
    """Queued jobs stop at once; running ones at their next progress report."""
    if job.status in TERMINAL:
        return job
    # The runs first, then the job: the order claim_run and finish_run lock them in, so a cancel
    # racing a worker's claim waits for it instead of deadlocking (tests/test_jobs_cancel_race.py).
    session.execute(
        update(Run)
        .where(Run.job_id == job.id, Run.status == RunStatus.QUEUED)
        .values(status=RunStatus.CANCELLED, finished_at=utcnow())
    )
    job.cancel_requested = True
    session.flush()
    finalize_job(session, job.id)
    session.flush()
    return job


# --- the worker's side ---------------------------------------------------------------------


def seed_jobs(
    session: Session,
    *,
    presets: Iterable[str],
    algorithms: Iterable[str],
    env_steps: int,
    restarts: int,
    eval_episodes: int,
    seed: int = 0,
) -> list[Job]:
    """One job (purpose 'seed') per preset and algorithm, with the registry's defaults."""
    out = []
    for name in presets:
        spec = preset(name)
        row = specs.store(session, spec)
        for entry in default_portfolio([a for a in algorithms if a in registry.ALGORITHMS]):
            selection = Selection(
                algorithm=entry.algorithm,
                hyperparameters=entry.hyperparameters,
                source="default",
                reason=f"seeding the library: {entry.why} on preset {name}",
                confidence=0.0,
                feature_version=FEATURE_VERSION,
                features=extract(spec),
            )
            out.append(
                jobs.insert_job(
                    session,
                    spec_row=row,
                    selection=selection,
                    budget_env_steps=env_steps,
                    restarts=restarts,
                    seed=seed,
                    eval_episodes=eval_episodes,
                    purpose="seed",
                )
            )
    return out
