"""Celery tasks. They take ids, never objects; the database owns every state."""

from __future__ import annotations

import logging

from sqlalchemy.orm import Session

from app import jobs, queue
from app.cognition import self_learning
from app.db import session_factory
from app.models import PolicyRecord, RunStatus
from app.queue import (
    EXPORT_POLICY,
    REAP,
    SELF_LEARNING_ADVANCE,
    SELF_LEARNING_START,
    TRAIN_RUN,
    celery_app,
)
from app.schedule import claim_ticks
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


@app.task(name=SELF_LEARNING_START, ignore_result=True)
def self_learning_start() -> str | None:
    """Beat: start a self-learning cycle with the settings' plan, unless one is under way.

    Once per interval whatever beat does (two beats, a restarted one): app.schedule claims the tick."""
    with session_factory()() as session:
        if not claim_ticks(
            session,
            "self_learning",
            get_settings().self_learning_interval_s or 3600.0,
            claimed_by=jobs.worker_name(),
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
        self_learning.send_runs(session, run_ids)
        log.info(
            "self-learning cycle %s started with %d candidate(s)", cycle.id, len(cycle.candidates)
        )
        return cycle.id


@app.task(name=SELF_LEARNING_ADVANCE, ignore_result=True)
def self_learning_advance() -> list[str]:
    """Beat: close the cycles whose candidate jobs are all over (or that ran past their timeout)."""
    with session_factory()() as session, session.begin():
        return self_learning.advance(session)


@app.task(name=REAP, ignore_result=True)
def reap() -> dict[str, int]:
    """Housekeeping on beat, once per tick however many beats send it (app.schedule)."""
    settings = get_settings()
    with session_factory()() as session:
        ticks = claim_ticks(
            session, "reap", settings.reaper_interval_s, claimed_by=jobs.worker_name()
        )
        if not ticks:
            return {}
        counts = reap_once(session)
    log.info("reaper ticks %s: %s", ticks, counts)
    return counts


def reap_once(session: Session) -> dict[str, int]:
    """Requeue runs whose worker died, send runs that never reached the broker or that it lost."""
    counts = {"requeued": 0, "failed": 0, "sent": 0, "resent": 0}
    for run in jobs.stale_runs(session):
        if jobs.requeue_run(session, run, error="worker stopped reporting"):
            counts["requeued"] += 1
        else:
            jobs.finish_run(
                session,
                run,
                RunStatus.FAILED,
                error=f"worker lost; gave up after {run.attempts} attempt(s)",
            )
            counts["failed"] += 1
    session.commit()
    counts["sent"] = jobs.send_runs(session, [r.id for r in jobs.undispatched_runs(session)])
    held = queue.held_runs()
    if held is not None:
        lost = jobs.lost_runs(session, held)
        if lost:
            log.warning("the broker lost %d queued run(s); sending them again", len(lost))
            counts["resent"] = jobs.send_runs(session, [r.id for r in lost])
    return counts
