"""Celery tasks. They take ids, never objects; the database owns every state."""

from __future__ import annotations

import logging
from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import queue
from app.artifacts import retention
from app.db import db_now, session_factory
from app.errors import TRANSIENT_DB_ERRORS
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.models import PolicyRecord, RunStatus
from app.queue import (
    EXPORT_POLICY,
    PRUNE_ARTIFACTS,
    PRUNE_INTERVAL_S,
    REAP,
    SELF_LEARNING_ADVANCE,
    SELF_LEARNING_START,
    TRAIN_RUN,
    celery_app,
)
from app.self_learning import service as self_learning
from app.self_learning.schedule import claim_ticks
from app.settings import get_settings
from worker.runner import run_training

log = logging.getLogger("cogrl.worker")
app = celery_app()


@app.task(name=TRAIN_RUN, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def train_run(run_id: str) -> str:
    """Train and evaluate one restart; idempotent by run id."""
    outcome = run_training(run_id)
    close_cycle_after(run_id)
    return outcome


def close_cycle_after(run_id: str) -> None:
    """A self-learning candidate's last run closes its cycle here, so no process waits for it."""
    try:
        with session_factory()() as session, session.begin():
            closed = self_learning.after_run(session, run_id)
        if closed:
            log.info("self-learning cycle(s) closed: %s", ", ".join(closed))
    except Exception:  # the beat's advance task closes it later
        log.exception("closing the cycle after run %s failed", run_id)


@app.task(name=EXPORT_POLICY, acks_late=True, ignore_result=True)
def export_policy(policy_id: str) -> str:
    """The ONNX and TorchScript files of a policy made before the worker wrote them (idempotent:
    a policy that has them, or a recorded refusal, is left alone)."""
    from worker.export import convert_policy

    with session_factory()() as session, session.begin():
        policy = session.get(PolicyRecord, policy_id)
        if policy is None:
            return "missing"
        outcome = convert_policy(session, policy)
    log.info("export of policy %s: %s", policy_id, outcome)
    return outcome


@app.task(name=PRUNE_ARTIFACTS, ignore_result=True)
def prune_artifacts() -> dict[str, int]:
    """Beat: delete the artifacts no longer kept (finished runs' checkpoints; with
    COGRL_RETENTION_DAYS, old jobs' recordings that no case points to), once per tick."""
    with session_factory()() as session:
        if not claim_ticks(
            session,
            "prune_artifacts",
            PRUNE_INTERVAL_S,
            claimed_by=job_runs.worker_name(),
            catch_up=1,
        ):
            return {}
        counts = retention.prune(session, retention_days=get_settings().retention_days)
    if any(counts.values()):
        log.info("artifacts pruned: %s", counts)
    return counts


@app.task(name=SELF_LEARNING_START, ignore_result=True)
def self_learning_start() -> str | None:
    """Beat: start a self-learning cycle with the settings' plan, unless one is under way.

    Once per interval whatever beat does (two beats, a restarted one): app.self_learning.schedule claims the tick."""
    with session_factory()() as session:
        if not claim_ticks(
            session,
            "self_learning",
            get_settings().self_learning_interval_s or 3600.0,
            claimed_by=job_runs.worker_name(),
            catch_up=1,
        ):
            return None
        if not self_learning.has_active_cases(session):
            log.info("self-learning: the library has no active case yet")
            return None
        try:
            cycle, run_ids = self_learning.start_cycle(
                session, plan=self_learning.make_plan(), trigger="beat", actor="beat"
            )
        except self_learning.CycleBusy as exc:
            session.rollback()
            log.info("self-learning: not starting a cycle: %s", exc)
            return None
        session.commit()
        jobs.send_runs(session, run_ids)
        log.info(
            "self-learning cycle %s started with %d candidate(s)", cycle.id, len(cycle.candidates)
        )
        return cycle.id


@app.task(name=SELF_LEARNING_ADVANCE, ignore_result=True)
def self_learning_advance() -> list[str]:
    """Beat: close the cycles whose candidate jobs are all over (or that ran past their timeout)."""
    with session_factory()() as session, session.begin():
        return self_learning.advance(session)


class Watch:
    """What this reaper process has seen of the database, by the database's clock.

    A silent run is judged only over time the reaper itself watched: a run is requeued when its
    heartbeat is older than the timeout *and* the reaper has reached the database without a
    break for at least as long. When it could not reach the database (an outage: the workers
    most likely could not either), when its last contact is older than a heartbeat timeout, or
    than two of its ticks where those are longer (the reaper, or the whole host, was stopped or
    asleep; the ticks' bound keeps a reaper that ticks slower than the timeout judging at all),
    and when the process is new, it starts watching again from its next contact; every worker
    then has one whole heartbeat timeout after the database's return to beat, and beats come an
    interval apart. Dead workers are found one timeout later after an outage; live ones are
    never reaped for it."""

    since: datetime | None = None  # start of the unbroken contact
    last: datetime | None = None  # latest contact

    def contact(self, now: datetime, timeout_s: float, every_s: float) -> float:
        """Note a contact at `now`; the seconds watched without a break, up to now."""
        if (
            self.since is None
            or self.last is None
            or now - self.last > timedelta(seconds=max(timeout_s, 2 * every_s))
        ):
            self.since = now
        self.last = now
        return (now - self.since).total_seconds()

    def lost(self) -> None:
        self.since = self.last = None


WATCH = Watch()


@app.task(name=REAP, ignore_result=True)
def reap() -> dict[str, int]:
    """Housekeeping on beat, once per tick however many beats send it (app.self_learning.schedule)."""
    settings = get_settings()
    try:
        with session_factory()() as session:
            ticks = claim_ticks(
                session, "reap", settings.reaper_interval_s, claimed_by=job_runs.worker_name()
            )
            now = session.scalar(select(db_now()))
            assert now is not None  # a SELECT of one expression returns one row
            watched = WATCH.contact(now, settings.heartbeat_timeout_s, settings.reaper_interval_s)
            if not ticks:
                return {}
            counts = reap_once(session, judge_silence=watched >= settings.heartbeat_timeout_s)
    except TRANSIENT_DB_ERRORS as exc:
        if WATCH.since is not None:
            log.warning(
                "reaper: database unavailable (%s); no run is judged silent until %.0f s after "
                "it is back",
                type(exc).__name__,
                settings.heartbeat_timeout_s,
            )
        WATCH.lost()
        return {}
    log.info("reaper ticks %s: %s", ticks, counts)
    return counts


def reap_once(session: Session, judge_silence: bool = True) -> dict[str, int]:
    """Requeue runs whose worker died, send runs that never reached the broker or that it lost.
    `judge_silence` False: the reaper has not watched a whole heartbeat timeout (Watch), so no
    run is requeued for silence this tick; the rest of the housekeeping goes on."""
    counts = {"requeued": 0, "failed": 0, "sent": 0, "resent": 0}
    for run in job_runs.stale_runs(session) if judge_silence else []:
        if job_runs.requeue_run(session, run, error="worker stopped reporting"):
            counts["requeued"] += 1
        else:
            job_runs.finish_run(
                session,
                run,
                RunStatus.FAILED,
                error=f"worker lost; gave up after {run.attempts} attempt(s)",
            )
            counts["failed"] += 1
    session.commit()
    counts["sent"] = jobs.send_runs(session, [r.id for r in job_runs.undispatched_runs(session)])
    held = queue.held_runs()
    if held is not None:
        lost = job_runs.lost_runs(session, held)
        if lost:
            log.warning("the broker lost %d queued run(s); sending them again", len(lost))
            counts["resent"] = jobs.send_runs(session, [r.id for r in lost])
    return counts
